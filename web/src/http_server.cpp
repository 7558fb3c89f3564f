#include "psfcam/web/http_server.hpp"

#include <spdlog/spdlog.h>

#include <array>
#include <atomic>
#include <boost/asio.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <boost/beast/websocket.hpp>
#include <condition_variable>
#include <deque>
#include <mutex>
#include <optional>
#include <thread>

#include "psfcam/web/chart_view.hpp"
#include "psfcam/web/session_view.hpp"
#include "psfcam/web/static_files.hpp"

namespace psfcam::web {
namespace beast = boost::beast;
namespace http = beast::http;
namespace websocket = beast::websocket;
namespace net = boost::asio;
using tcp = net::ip::tcp;
using nlohmann::json;

namespace {

constexpr std::size_t kMaxQueuedBytes = 16u << 20;  // per WebSocket, before notifications are dropped
constexpr auto kIdleTimeout = std::chrono::seconds(60);
// Only this origin's scripts, styles, images and connections (WebSocket included: 'self' covers ws:).
constexpr const char* kCsp =
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; connect-src "
    "'self'; "
    "frame-ancestors 'none'; base-uri 'none'; form-action 'none'";

class WsSession;

// An open HTTP or WebSocket connection, as stop() sees it.
class Connection {
 public:
  virtual ~Connection() = default;
  // Closes the socket on the connection's own strand: its pending operations end with an error
  // and it starts no new ones, so its last handler runs (and frees it) on an io thread.
  virtual void shut_down() = 0;
};

struct Shared {
  HttpOptions opt;
  SessionView view;
  ChartView charts;
  bool loopback = true;
  std::atomic<int> active{0};
  std::mutex m;
  std::vector<std::weak_ptr<WsSession>> websockets;    // to close their peers on stop()
  std::vector<std::weak_ptr<Connection>> connections;  // every open connection, for stop()

  void track(std::weak_ptr<Connection> c) {
    std::lock_guard lk(m);
    connections.erase(
        std::remove_if(connections.begin(), connections.end(), [](const auto& w) { return w.expired(); }),
        connections.end());
    connections.push_back(std::move(c));
  }
  Shared(HttpOptions o)
      : opt(std::move(o)), view(opt.sessions_root, opt.only_session), charts(opt.charts_dir) {}
};

// Frees a connection slot when the last owner (the HTTP, then the WebSocket session) goes.
struct Slot {
  std::shared_ptr<Shared> s;
  explicit Slot(std::shared_ptr<Shared> sh) : s(std::move(sh)) { ++s->active; }
  ~Slot() { --s->active; }
};

std::pair<std::string, unsigned short> split_host_port(const std::string& s) {
  const auto colon = s.rfind(':');
  if (colon == std::string::npos || colon == 0)
    throw std::runtime_error("http.listen: expected HOST:PORT, got '" + s + "'");
  std::string host = s.substr(0, colon);
  if (host.size() > 2 && host.front() == '[' && host.back() == ']') host = host.substr(1, host.size() - 2);
  int port = -1;
  try {
    port = std::stoi(s.substr(colon + 1));
  } catch (const std::exception&) {
  }
  if (port < 0 || port > 65535)
    throw std::runtime_error("http.listen: '" + s + "' has no port number 0-65535");
  return {host, static_cast<unsigned short>(port)};
}

// The host name of a Host header ("127.0.0.1:8080" → "127.0.0.1", "[::1]:80" → "[::1]").
std::string_view host_name(std::string_view host) {
  if (!host.empty() && host.front() == '[') return host.substr(0, host.find(']') + 1);
  return host.substr(0, host.find(':'));
}

bool host_allowed(const Shared& s, std::string_view host) {
  if (!s.loopback) return true;
  const std::string_view h = host_name(host);
  return h == "localhost" || h == "[::1]" || h.rfind("127.", 0) == 0;
}

Reply route(const Shared& s, std::string_view target) {
  const std::size_t q = target.find('?');
  const std::string_view path = target.substr(0, q);
  const std::string_view query = q == std::string_view::npos ? std::string_view() : target.substr(q + 1);
  // Nothing is percent-decoded and no name may climb: a path with '%', '\\', ".." or a control
  // character is refused before it reaches a handler.
  const bool control =
      std::any_of(path.begin(), path.end(), [](char c) { return static_cast<unsigned char>(c) < 0x20; });
  const bool charts = path == "/api/charts" || path.rfind("/api/charts/", 0) == 0;
  if (path.empty() || path.front() != '/' || path.find("..") != std::string_view::npos ||
      path.find('%') != std::string_view::npos || path.find('\\') != std::string_view::npos || control)
    // Under /api/charts a refused name and a missing one look the same.
    return charts ? ChartView::not_found()
                  : error_reply(400,
                                "path: '" + std::string(path.substr(0, 200)) +
                                    "' is refused (no '..', '%' or '\\\\')",
                                "path");
  if (path == "/api/info") {
    json info{{"websocket", static_cast<bool>(s.opt.rpc)},
              {"only_session", s.opt.only_session},
              {"max_message_bytes", s.opt.max_message_bytes}};
    info.update(s.opt.info);
    return {200, "application/json", info.dump(), false};
  }
  if (charts) return s.charts.get(path);
  if (path.rfind("/api/", 0) == 0) return s.view.get(path, query);
  const std::string_view name = path == "/" ? std::string_view("index.html") : path.substr(1);
  for (const auto& f : static_files())
    if (f.name == name) return {200, std::string(f.content_type), std::string(f.bytes), false};
  return error_reply(404, "no such resource '" + std::string(path.substr(0, 200)) + "'", "path");
}

http::response<http::string_body> make_response(unsigned version, bool keep_alive, const Reply& r) {
  http::response<http::string_body> res{static_cast<http::status>(r.status), version};
  res.set(http::field::server, "psfcam");
  res.set(http::field::content_type, r.content_type);
  res.set(http::field::cache_control, r.cacheable ? "private, max-age=3600" : "no-store");
  res.set("X-Content-Type-Options", "nosniff");
  res.set("X-Frame-Options", "DENY");
  res.set("Referrer-Policy", "no-referrer");
  res.set("Content-Security-Policy", kCsp);
  res.keep_alive(keep_alive);
  res.body() = r.body;
  res.prepare_payload();
  return res;
}

std::string strip_newline(std::string s) {
  while (!s.empty() && (s.back() == '\n' || s.back() == '\r')) s.pop_back();
  return s;
}

class WsSession : public Connection, public std::enable_shared_from_this<WsSession> {
 public:
  WsSession(tcp::socket&& socket, std::shared_ptr<Slot> slot)
      : ws_(std::move(socket)), slot_(std::move(slot)) {}

  void run(http::request<http::string_body> req) {
    ws_.set_option(websocket::stream_base::timeout::suggested(beast::role_type::server));
    ws_.set_option(websocket::stream_base::decorator(
        [](websocket::response_type& res) { res.set(http::field::server, "psfcam"); }));
    // The socket's message limit: a longer message fails the connection with close code 1009.
    ws_.read_message_max(slot_->s->opt.max_message_bytes);
    ws_.text(true);
    slot_->s->track(shared_from_this());
    ws_.async_accept(req, beast::bind_front_handler(&WsSession::on_accept, shared_from_this()));
  }

  void shut_down() override {
    net::post(ws_.get_executor(), [self = shared_from_this()] {
      beast::error_code ec;
      beast::get_lowest_layer(self->ws_).socket().shutdown(tcp::socket::shutdown_both, ec);
      beast::get_lowest_layer(self->ws_).close();
    });
  }

  // Also called by HttpServer::stop() once the io threads have ended.
  void finish() {
    if (closed_) return;
    closed_ = true;
    peer_.reset();  // unsubscribes it from the daemon's events
  }

 private:
  void on_accept(beast::error_code ec) {
    if (ec) return;
    std::weak_ptr<WsSession> weak = shared_from_this();
    {
      std::lock_guard lk(slot_->s->m);
      auto& all = slot_->s->websockets;
      all.erase(std::remove_if(all.begin(), all.end(), [](const auto& w) { return w.expired(); }), all.end());
      all.push_back(weak);
    }
    peer_ = slot_->s->opt.rpc([weak](const std::string& line) {
      if (auto self = weak.lock())
        net::post(self->ws_.get_executor(),
                  [self, line] { self->enqueue(strip_newline(line), /*droppable=*/true); });
    });
    read();
  }

  void read() { ws_.async_read(buffer_, beast::bind_front_handler(&WsSession::on_read, shared_from_this())); }

  void on_read(beast::error_code ec, std::size_t) {
    if (ec) {
      if (ec == websocket::error::message_too_big)
        spdlog::warn("websocket: a message over max_message_bytes ({}) closed the connection",
                     slot_->s->opt.max_message_bytes);
      return finish();
    }
    if (closed_) return;
    const std::string message = beast::buffers_to_string(buffer_.data());
    buffer_.consume(buffer_.size());
    std::string reply = peer_->handle(message);
    if (!reply.empty()) enqueue(strip_newline(std::move(reply)), false);
    read();
  }

  void enqueue(std::string line, bool droppable) {
    if (closed_) return;
    if (droppable && queued_bytes_ > kMaxQueuedBytes) return;
    queued_bytes_ += line.size();
    out_.push_back(std::move(line));
    if (!writing_) write();
  }

  void write() {
    writing_ = true;
    ws_.async_write(net::buffer(out_.front()),
                    [self = shared_from_this()](beast::error_code ec, std::size_t) {
                      self->queued_bytes_ -= self->out_.front().size();
                      self->out_.pop_front();
                      if (ec) return self->finish();
                      if (!self->out_.empty())
                        self->write();
                      else
                        self->writing_ = false;
                    });
  }

 private:
  websocket::stream<beast::tcp_stream> ws_;
  std::shared_ptr<Slot> slot_;
  beast::flat_buffer buffer_;
  std::unique_ptr<RpcPeer> peer_;
  std::deque<std::string> out_;
  std::size_t queued_bytes_ = 0;
  bool writing_ = false;
  bool closed_ = false;
};

class HttpSession : public Connection, public std::enable_shared_from_this<HttpSession> {
 public:
  HttpSession(tcp::socket&& socket, std::shared_ptr<Slot> slot)
      : stream_(std::move(socket)), slot_(std::move(slot)) {}
  void run() {
    slot_->s->track(shared_from_this());
    net::dispatch(stream_.get_executor(), beast::bind_front_handler(&HttpSession::read, shared_from_this()));
  }

  // Runs after any upgrade (the same strand): then the socket is the WebSocket's, shut down too, in
  // case stop() listed the connections before that WebSocket was registered.
  void shut_down() override {
    net::post(stream_.get_executor(), [self = shared_from_this()] {
      beast::error_code ec;
      self->stream_.socket().shutdown(tcp::socket::shutdown_both, ec);
      self->stream_.close();
      if (auto ws = self->upgraded_.lock()) ws->shut_down();
    });
  }

 private:
  const Shared& shared() const { return *slot_->s; }

  void read() {
    parser_.emplace();
    parser_->header_limit(static_cast<std::uint32_t>(shared().opt.max_header_bytes));
    parser_->body_limit(shared().opt.max_message_bytes);
    stream_.expires_after(kIdleTimeout);
    http::async_read(stream_, buffer_, *parser_,
                     beast::bind_front_handler(&HttpSession::on_read, shared_from_this()));
  }

  void on_read(beast::error_code ec, std::size_t) {
    if (ec == http::error::header_limit)
      return send(make_response(11, false,
                                error_reply(431,
                                            "request header: longer than max_header_bytes (" +
                                                std::to_string(shared().opt.max_header_bytes) + ")",
                                            "header")));
    if (ec == http::error::body_limit)
      return send(make_response(11, false,
                                error_reply(413,
                                            "request body: longer than max_message_bytes (" +
                                                std::to_string(shared().opt.max_message_bytes) + ")",
                                            "body")));
    if (ec) return close();
    http::request<http::string_body> req = parser_->release();
    const bool keep = req.keep_alive();
    if (!host_allowed(shared(), req[http::field::host]))
      return send(make_response(req.version(), false,
                                error_reply(421, "host: this server answers to the loopback only", "host")));
    if (req.method() != http::verb::get)
      return send(
          make_response(req.version(), false, error_reply(405, "method: only GET is served", "method")));
    if (websocket::is_upgrade(req)) return upgrade(std::move(req));
    send(make_response(req.version(), keep, route(shared(), req.target())));
  }

  void upgrade(http::request<http::string_body> req) {
    if (!shared().opt.rpc || req.target() != "/ws")
      return send(make_response(req.version(), false,
                                error_reply(404, "no WebSocket here (it is /ws on psfcamd)", "path")));
    // Browsers send Origin with every WebSocket: a page from another origin must not reach the API.
    const std::string_view origin = req[http::field::origin];
    if (!origin.empty() && origin != "http://" + std::string(req[http::field::host]))
      return send(make_response(req.version(), false,
                                error_reply(403, "origin: a cross-origin WebSocket is refused", "origin")));
    stream_.expires_never();
    auto ws = std::make_shared<WsSession>(stream_.release_socket(), slot_);
    upgraded_ = ws;
    ws->run(std::move(req));
  }

  void send(http::response<http::string_body>&& res) {
    res_ = std::move(res);
    http::async_write(stream_, res_, [self = shared_from_this()](beast::error_code ec, std::size_t) {
      if (ec || !self->res_.keep_alive()) return self->close();
      self->read();
    });
  }

  // Half-closes, then reads and drops what the client still sends (at most 1 MiB, for 2 s), so the
  // unread rest of a refused request does not reset the connection before the reply is read.
  void close() {
    beast::error_code ec;
    stream_.socket().shutdown(tcp::socket::shutdown_send, ec);
    stream_.expires_after(std::chrono::seconds(2));
    drain(0);
  }

  void drain(std::size_t dropped) {
    if (dropped > (1u << 20)) return;
    stream_.async_read_some(net::buffer(scratch_),
                            [self = shared_from_this(), dropped](beast::error_code ec, std::size_t n) {
                              if (!ec) self->drain(dropped + n);
                            });
  }

  beast::tcp_stream stream_;
  std::shared_ptr<Slot> slot_;
  std::weak_ptr<WsSession> upgraded_;  // the WebSocket this connection became
  beast::flat_buffer buffer_;
  std::optional<http::request_parser<http::string_body>> parser_;
  http::response<http::string_body> res_;
  std::array<char, 4096> scratch_{};
};

}  // namespace

bool is_loopback_address(const std::string& host) {
  boost::system::error_code ec;
  const auto addr = net::ip::make_address(host, ec);
  if (ec) throw std::runtime_error("'" + host + "' is not an IP address");
  return addr.is_loopback();
}

// The acceptor lives on its own strand: its accept handler and stop()'s close never run at once
// on the two io threads (an acceptor is not thread-safe).
struct HttpServer::Impl {
  std::shared_ptr<Shared> shared;
  net::io_context io{2};
  net::strand<net::io_context::executor_type> accept_strand = net::make_strand(io);
  tcp::acceptor acceptor{accept_strand};
  std::vector<std::thread> threads;
  std::string host;
  unsigned short port = 0;
  std::mutex m;
  std::condition_variable cv;
  int running = 0;  // io threads still in io.run()

  void accept() {
    acceptor.async_accept(net::make_strand(io), [this](beast::error_code ec, tcp::socket socket) {
      if (ec == net::error::operation_aborted || !acceptor.is_open()) return;
      if (!ec) {
        if (shared->active.load() >= shared->opt.max_connections) {
          // Tiny, so the write cannot block: the client learns why before the close.
          static const std::string busy =
              "HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n";
          beast::error_code wec;
          net::write(socket, net::buffer(busy), wec);
          socket.close(wec);
        } else {
          std::make_shared<HttpSession>(std::move(socket), std::make_shared<Slot>(shared))->run();
        }
      }
      accept();
    });
  }

  // On the accept strand: no connection is accepted after this, and every open one (each
  // registered by the accept handler, on this strand, or by its HTTP session) is shut down.
  void close_all() {
    beast::error_code ec;
    acceptor.close(ec);
    std::vector<std::shared_ptr<Connection>> open;
    {
      std::lock_guard lk(shared->m);
      for (const auto& w : shared->connections)
        if (auto c = w.lock()) open.push_back(std::move(c));
    }
    for (const auto& c : open) c->shut_down();
  }
};

HttpServer::HttpServer(HttpOptions options) : impl_(std::make_unique<Impl>()) {
  impl_->shared = std::make_shared<Shared>(std::move(options));
}

HttpServer::~HttpServer() { stop(); }

void HttpServer::start() {
  auto& d = *impl_;
  const auto [host, port] = split_host_port(d.shared->opt.listen);
  d.host = host;
  d.shared->loopback = is_loopback_address(host);
  const tcp::endpoint ep(net::ip::make_address(host), port);
  beast::error_code ec;
  d.acceptor.open(ep.protocol(), ec);
  if (!ec) d.acceptor.set_option(net::socket_base::reuse_address(true), ec);
  if (!ec) d.acceptor.bind(ep, ec);
  if (!ec) d.acceptor.listen(net::socket_base::max_listen_connections, ec);
  if (ec) throw std::runtime_error("http.listen " + d.shared->opt.listen + ": " + ec.message());
  d.port = d.acceptor.local_endpoint().port();
  net::dispatch(d.accept_strand, [&d] { d.accept(); });
  d.running = 2;
  for (int i = 0; i < 2; ++i)
    d.threads.emplace_back([&d] {
      d.io.run();
      std::lock_guard lk(d.m);
      --d.running;
      d.cv.notify_all();
    });
}

// Stops accepting, closes every connection and lets the io threads run what is left until they
// run out of work, so every handler ends on an io thread and nothing is destroyed while one runs;
// then joins them. Work still left after kStopGrace (a slow disk read, a long RPC call) makes
// io.stop() end the threads after their current handler; what is still queued is destroyed with
// the io_context, after the join.
void HttpServer::stop() {
  auto& d = *impl_;
  if (d.threads.empty()) return;
  constexpr auto kStopGrace = std::chrono::seconds(5);
  net::post(d.accept_strand, [&d] { d.close_all(); });
  {
    std::unique_lock lk(d.m);
    if (!d.cv.wait_for(lk, kStopGrace, [&d] { return d.running == 0; })) {
      spdlog::warn("http: connections still busy {} s after stop; stopping the io threads",
                   std::chrono::duration_cast<std::chrono::seconds>(kStopGrace).count());
      d.io.stop();
    }
  }
  for (auto& t : d.threads) t.join();
  d.threads.clear();
  // The io threads are gone: drop every peer now, so no notification is posted to a closing context.
  std::lock_guard lk(d.shared->m);
  for (auto& w : d.shared->websockets)
    if (auto ws = w.lock()) ws->finish();
  d.shared->websockets.clear();
  d.shared->connections.clear();
}

unsigned short HttpServer::port() const { return impl_->port; }

std::string HttpServer::url() const {
  std::string h = impl_->host;
  if (h == "0.0.0.0") h = "127.0.0.1";
  if (h == "::") h = "::1";
  if (h.find(':') != std::string::npos) h = "[" + h + "]";
  return "http://" + h + ":" + std::to_string(port()) + "/";
}

}  // namespace psfcam::web
