#include "psfcam/daemon/server.hpp"

#include <spdlog/spdlog.h>
#include <sys/stat.h>

#include <algorithm>
#include <asio.hpp>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <deque>
#include <filesystem>
#include <map>
#include <mutex>
#include <optional>
#include <thread>

#include "psfcam/pipeline/allocator.hpp"
#include "psfcam/proto/protocol.hpp"

namespace psfcam::daemon {
namespace fs = std::filesystem;
using asio::generic::stream_protocol;

namespace {

using Clock = std::chrono::steady_clock;

// An unauthenticated TCP peer may send only lines this long (system.hello carries a token and a name).
constexpr std::size_t kMaxUnauthenticatedMessageBytes = 16u << 10;
// A connection whose queue reached this is followed by malloc_trim when it is released: the daemon
// keeps freed buffers in the heap (pipeline::keep_freed_buffers), so a flood of unread replies
// would otherwise stay resident after the client is gone.
constexpr std::size_t kTrimAfterQueuedBytes = 4u << 20;
constexpr double kMaxBackoffS = 60;
// One turn of a connection on an io thread: at most this many requests or this long.
constexpr int kLinesPerTurn = 8;
constexpr auto kTurn = std::chrono::milliseconds(5);

Clock::duration seconds(double s) {
  return std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(s));
}

std::string fmt_s(double s) {
  char b[32];
  std::snprintf(b, sizeof b, "%g", s);
  return b;
}

// Connection slots (Unix socket; TCP, of which some not yet authenticated) and, per address, the
// failed tokens and the time until which that address is refused.
class Gate {
 public:
  // `on_count` gets the number of connections holding a slot each time it changes, under the
  // gate's lock (so the daemon's count is never left at a stale value by a reordering).
  Gate(const config::DaemonConfig& cfg, std::function<void(int)> on_count)
      : cfg_(cfg), on_count_(std::move(on_count)) {}
  enum class Kind { unix_socket, tcp };

  struct Refusal {
    std::string limit;
    std::string message;
    nlohmann::json value;
    double retry_after_s = 0;
  };

  // Takes a slot for a new connection, or says which limit refuses it.
  std::optional<Refusal> admit(Kind kind, const std::string& address) {
    std::lock_guard lk(m_);
    const auto now = Clock::now();
    if (kind == Kind::unix_socket) {
      if (unix_ >= cfg_.limits.max_clients)
        return Refusal{
            "max_clients",
            std::to_string(cfg_.limits.max_clients) + " clients are connected to the Unix socket already",
            cfg_.limits.max_clients};
      ++unix_;
      counted();
      return std::nullopt;
    }
    const auto& t = cfg_.tcp_limits;
    if (auto it = failures_.find(address); it != failures_.end() && it->second.until > now) {
      const double wait = std::chrono::duration<double>(it->second.until - now).count();
      const bool locked = it->second.count >= t.max_failed_auth;
      return Refusal{locked ? "tcp.max_failed_auth" : "tcp.auth_backoff_ms",
                     std::to_string(it->second.count) + " failed token(s) from " + address +
                         ": refused for another " + fmt_s(wait) + " s",
                     locked ? nlohmann::json(t.max_failed_auth) : nlohmann::json(t.auth_backoff_ms), wait};
    }
    if (tcp_ >= t.max_clients)
      return Refusal{"tcp.max_clients", std::to_string(t.max_clients) + " TCP clients are connected already",
                     t.max_clients};
    if (unauth_ >= t.max_unauthenticated)
      return Refusal{
          "tcp.max_unauthenticated",
          std::to_string(t.max_unauthenticated) + " TCP connections are waiting to authenticate already",
          t.max_unauthenticated};
    ++tcp_;
    ++unauth_;
    counted();
    return std::nullopt;
  }

  void authenticated(const std::string& address) {
    std::lock_guard lk(m_);
    --unauth_;
    failures_.erase(address);
  }

  // Records a failed token; returns how long the address is now refused.
  double failed(const std::string& address) {
    std::lock_guard lk(m_);
    const auto& t = cfg_.tcp_limits;
    const auto now = Clock::now();
    if (failures_.size() > 4096) prune(now);
    auto& f = failures_[address];
    if (now - f.last > seconds(t.auth_lockout_s)) f.count = 0;  // an old run of failures is forgotten
    f.last = now;
    ++f.count;
    const double wait =
        f.count >= t.max_failed_auth
            ? t.auth_lockout_s
            : std::min(kMaxBackoffS, t.auth_backoff_ms / 1000 * std::ldexp(1.0, std::min(f.count - 1, 30)));
    f.until = now + seconds(wait);
    return wait;
  }

  void released(Kind kind, bool authenticated) {
    std::lock_guard lk(m_);
    if (kind == Kind::unix_socket) {
      --unix_;
    } else {
      --tcp_;
      if (!authenticated) --unauth_;
    }
    counted();
  }

 private:
  void counted() {
    if (on_count_) on_count_(unix_ + tcp_);
  }
  struct Failures {
    int count = 0;
    Clock::time_point last{};
    Clock::time_point until{};
  };
  void prune(Clock::time_point now) {
    for (auto it = failures_.begin(); it != failures_.end();)
      it = it->second.until < now && now - it->second.last > seconds(cfg_.tcp_limits.auth_lockout_s)
               ? failures_.erase(it)
               : std::next(it);
  }

  const config::DaemonConfig& cfg_;
  std::function<void(int)> on_count_;
  mutable std::mutex m_;
  int unix_ = 0, tcp_ = 0, unauth_ = 0;
  std::map<std::string, Failures> failures_;
};

class Connection : public std::enable_shared_from_this<Connection> {
 public:
  Connection(stream_protocol::socket socket, Daemon& daemon, std::uint64_t id, Gate& gate, Gate::Kind kind,
             std::string address)
      : socket_(std::move(socket)),
        strand_(asio::make_strand(socket_.get_executor())),
        timer_(strand_),
        daemon_(daemon),
        cfg_(daemon.config()),
        gate_(gate),
        kind_(kind),
        address_(std::move(address)),
        framer_(kind == Gate::Kind::tcp
                    ? std::min(kMaxUnauthenticatedMessageBytes, cfg_.limits.max_message_bytes)
                    : cfg_.limits.max_message_bytes) {
    info_.id = id;
    info_.tcp = kind == Gate::Kind::tcp;
    info_.authenticated = !info_.tcp;
  }

  ~Connection() {
    if (peak_queued_ >= kTrimAfterQueuedBytes) pipeline::release_freed_buffers();
  }

  void start() {
    std::weak_ptr<Connection> weak = shared_from_this();
    info_.sink = [weak](const std::string& line) {
      if (auto self = weak.lock())
        asio::post(self->strand_, [self, line] { self->enqueue(line, /*event=*/true); });
    };
    started_ = last_activity_ = Clock::now();
    asio::dispatch(strand_, [self = shared_from_this()] {
      self->arm_timer();
      self->read();
    });
  }

  // Sends one line and closes (used to refuse a connection).
  void refuse(const std::string& line) {
    auto self = shared_from_this();
    auto buf = std::make_shared<std::string>(line);
    closed_ = true;
    asio::async_write(socket_, asio::buffer(*buf), [self, buf](std::error_code, std::size_t) {
      std::error_code ec;
      self->socket_.shutdown(stream_protocol::socket::shutdown_both, ec);
      self->socket_.close(ec);
    });
  }

 private:
  void read() {
    auto self = shared_from_this();
    socket_.async_read_some(asio::buffer(buf_),
                            asio::bind_executor(strand_, [self](std::error_code ec, std::size_t n) {
                              if (ec) return self->close();
                              self->on_data(n);
                            }));
  }

  void on_data(std::size_t n) {
    const auto now = last_activity_ = Clock::now();
    const bool was_mid_line = framer_.mid_line();
    items_.clear();
    framer_.feed(std::string_view(buf_.data(), n), items_);
    // A request's clock starts with its first byte.
    if (!framer_.mid_line())
      line_started_ = {};
    else if (!was_mid_line || !items_.empty())
      line_started_ = now;
    for (auto& item : items_) pending_.push_back(std::move(item));
    items_.clear();
    serve();
  }

  // Answers the lines read so far, a few per turn: a client that pipelines many requests yields
  // the io threads to other connections between turns. Reads again once all are answered.
  void serve() {
    const auto start = Clock::now();
    for (int n = 0; !pending_.empty() && !closed_ && !closing_ && !awaiting_; ++n) {
      if (n >= kLinesPerTurn || Clock::now() - start > kTurn) {
        asio::post(strand_, [self = shared_from_this()] { self->serve(); });
        return;
      }
      const proto::LineFramer::Item item = std::move(pending_.front());
      pending_.pop_front();
      if (item.oversized) {
        daemon_.counters().errors += 1;
        enqueue(proto::make_error(nullptr, proto::ErrorCode::invalid_request,
                                  "max_message_bytes: the message is longer than " +
                                      std::to_string(framer_.max_bytes()) + " bytes and was discarded",
                                  {{"limit", "max_message_bytes"}, {"value", framer_.max_bytes()}}),
                false);
        continue;
      }
      handle(item.line);
    }
    if (closed_ || closing_)
      pending_.clear();
    else if (!awaiting_)
      read();
  }

  // A request the daemon answers on its request pool (file reads) leaves this connection
  // awaiting: its next lines wait, in order, until the reply is queued; other connections go on.
  void handle(const std::string& line) {
    struct Handoff {
      std::mutex m;
      bool returned = false;
      std::optional<std::string> reply;
    };
    auto handoff = std::make_shared<Handoff>();
    auto self = shared_from_this();
    const bool was_authenticated = info_.authenticated;
    const int failures = info_.failed_auth;
    daemon_.handle(line, info_, [self, handoff](std::string reply) {
      std::lock_guard lk(handoff->m);
      if (!handoff->returned) {
        handoff->reply = std::move(reply);  // answered at once, on this strand
        return;
      }
      asio::post(self->strand_,
                 [self, reply = std::move(reply)]() mutable { self->resume(std::move(reply)); });
    });
    std::string reply;
    {
      std::lock_guard lk(handoff->m);
      handoff->returned = true;
      if (!handoff->reply) {
        awaiting_ = true;  // resume() runs on this strand, so after this handler
        return;
      }
      reply = std::move(*handoff->reply);
    }
    if (!was_authenticated && info_.authenticated) {
      gate_.authenticated(address_);
      framer_.set_max_bytes(cfg_.limits.max_message_bytes);
    }
    if (!reply.empty()) enqueue(std::move(reply), false);
    if (info_.failed_auth != failures) {
      daemon_.counters().auth_failures += 1;
      const double wait = gate_.failed(address_);
      spdlog::warn("client {} ({}): wrong token; the address is refused for {} s", info_.id, address_,
                   fmt_s(wait));
      finish();
    }
  }

  void resume(std::string reply) {
    awaiting_ = false;
    if (!reply.empty()) enqueue(std::move(reply), false);
    serve();
  }

  void enqueue(std::string line, bool event) {
    if (closed_ || closing_) return;
    if (event && pending_events_ >= cfg_.limits.max_pending_events) {
      daemon_.counters().events_dropped += 1;
      return;
    }
    // One budget for replies and events: a single message always fits an empty queue.
    if (queued_bytes_ > 0 && queued_bytes_ + line.size() > cfg_.limits.max_client_queue_bytes)
      return drop("max_client_queue_bytes", std::to_string(queued_bytes_ + line.size()) +
                                                " bytes of replies and events not read (limit " +
                                                std::to_string(cfg_.limits.max_client_queue_bytes) + ")");
    queued_bytes_ += line.size();
    peak_queued_ = std::max(peak_queued_, queued_bytes_);
    if (event) ++pending_events_;
    out_.push_back({std::move(line), event});
    if (!writing_) write();
  }

  void write() {
    writing_ = true;
    auto self = shared_from_this();
    asio::async_write(socket_, asio::buffer(out_.front().line),
                      asio::bind_executor(strand_, [self](std::error_code ec, std::size_t) {
                        self->writing_ = false;
                        self->last_activity_ = Clock::now();
                        if (!self->out_.empty()) {
                          self->queued_bytes_ -= self->out_.front().line.size();
                          if (self->out_.front().event) --self->pending_events_;
                          self->out_.pop_front();
                        }
                        if (ec || self->closed_) return self->close();
                        if (!self->out_.empty())
                          self->write();
                        else if (self->closing_)
                          self->close();
                      }));
  }

  void arm_timer() {
    double shortest = cfg_.limits.request_timeout_s;
    if (info_.tcp && !info_.authenticated) shortest = std::min(shortest, cfg_.tcp_limits.auth_timeout_s);
    if (cfg_.limits.idle_timeout_s > 0) shortest = std::min(shortest, cfg_.limits.idle_timeout_s);
    timer_.expires_after(seconds(std::clamp(shortest / 4, 0.02, 1.0)));
    timer_.async_wait([self = shared_from_this()](std::error_code ec) {
      if (ec || self->closed_) return;
      self->check_deadlines();
      if (!self->closed_) self->arm_timer();
    });
  }

  void check_deadlines() {
    const auto now = Clock::now();
    if (closing_) {
      if (now - closing_since_ > std::chrono::seconds(1)) close();  // the peer does not take the last line
      return;
    }
    const auto& l = cfg_.limits;
    if (info_.tcp && !info_.authenticated && now - started_ >= seconds(cfg_.tcp_limits.auth_timeout_s))
      return timeout(
          "tcp.auth_timeout_s", cfg_.tcp_limits.auth_timeout_s,
          "no system.hello with a valid token within " + fmt_s(cfg_.tcp_limits.auth_timeout_s) + " s");
    if (line_started_ != Clock::time_point{} && now - line_started_ >= seconds(l.request_timeout_s))
      return timeout("request_timeout_s", l.request_timeout_s,
                     "a request took longer than " + fmt_s(l.request_timeout_s) + " s to arrive");
    if (l.idle_timeout_s > 0 && now - last_activity_ >= seconds(l.idle_timeout_s))
      return timeout("idle_timeout_s", l.idle_timeout_s, "no traffic for " + fmt_s(l.idle_timeout_s) + " s");
  }

  // Closes after telling the peer which limit it broke (when its queue is empty enough to say so).
  void timeout(const char* limit, double value, const std::string& why) {
    spdlog::warn("client {}{}: {} ({}): disconnected", info_.id,
                 address_.empty() ? "" : " (" + address_ + ")", why, limit);
    daemon_.counters().clients_dropped += 1;
    if (out_.empty())
      enqueue(proto::make_error(nullptr, proto::ErrorCode::limit_exceeded, std::string(limit) + ": " + why,
                                {{"limit", limit}, {"value", value}}),
              false);
    finish();
  }

  // Closes at once, dropping what is queued (the peer is not reading).
  void drop(const char* limit, const std::string& why) {
    spdlog::warn("client {}{}: {} ({}): disconnected", info_.id,
                 address_.empty() ? "" : " (" + address_ + ")", why, limit);
    daemon_.counters().clients_dropped += 1;
    close();
  }

  // Closes once the queued lines are written.
  void finish() {
    if (closing_ || closed_) return;
    closing_ = true;
    closing_since_ = Clock::now();
    if (!writing_) close();
  }

  void close() {
    if (closed_) return;
    closed_ = true;
    daemon_.client_disconnected(info_);
    std::error_code ec;
    timer_.cancel();
    socket_.close(ec);
    // Free the unsent lines now; a write in flight still owns the front one until its handler runs.
    while (out_.size() > (writing_ ? 1u : 0u)) {
      queued_bytes_ -= out_.back().line.size();
      out_.pop_back();
    }
    gate_.released(kind_, info_.authenticated);
  }

  struct Out {
    std::string line;
    bool event = false;
  };

  stream_protocol::socket socket_;
  asio::strand<asio::any_io_executor> strand_;
  asio::steady_timer timer_;
  Daemon& daemon_;
  const config::DaemonConfig& cfg_;
  Gate& gate_;
  Gate::Kind kind_;
  std::string address_;  // TCP peer address; empty on the Unix socket
  proto::LineFramer framer_;
  std::vector<proto::LineFramer::Item> items_;
  std::deque<proto::LineFramer::Item> pending_;  // read, not yet answered
  std::array<char, 65536> buf_{};
  std::deque<Out> out_;
  std::size_t queued_bytes_ = 0, peak_queued_ = 0, pending_events_ = 0;
  bool writing_ = false;
  bool closing_ = false;
  bool closed_ = false;
  bool awaiting_ = false;  // a request of this connection is being answered on the request pool
  Clock::time_point started_{}, last_activity_{}, line_started_{}, closing_since_{};
  ClientInfo info_;
};

}  // namespace

struct Server::Impl {
  Daemon& daemon;
  const config::DaemonConfig& cfg;
  asio::io_context io;
  // The acceptors' and the tick's handlers, and stop(), run on this strand: the io_context has two
  // threads, and an acceptor closed on one while the other starts its next accept is a data race.
  asio::strand<asio::io_context::executor_type> control{io.get_executor()};
  asio::local::stream_protocol::acceptor unix_acceptor{io};
  asio::ip::tcp::acceptor tcp_acceptor{io};
  asio::steady_timer tick{control};
  std::function<void()> on_tick;
  std::atomic<std::uint64_t> next_id{1};
  Gate gate;
  bool owns_socket_file = false;

  Impl(Daemon& d, const config::DaemonConfig& c)
      : daemon(d), cfg(c), gate(c, [&d](int n) { d.set_clients(static_cast<std::size_t>(n)); }) {}

  void accept_unix() {
    unix_acceptor.async_accept(
        asio::bind_executor(control, [this](std::error_code ec, asio::local::stream_protocol::socket s) {
          if (!ec) adopt(stream_protocol::socket(std::move(s)), Gate::Kind::unix_socket, "");
          if (unix_acceptor.is_open()) accept_unix();
        }));
  }
  void accept_tcp() {
    tcp_acceptor.async_accept(
        asio::bind_executor(control, [this](std::error_code ec, asio::ip::tcp::socket s) {
          if (!ec) {
            std::error_code pec;
            const auto peer = s.remote_endpoint(pec);
            const std::string address = pec ? "?" : peer.address().to_string();
            adopt(stream_protocol::socket(std::move(s)), Gate::Kind::tcp, address);
          }
          if (tcp_acceptor.is_open()) accept_tcp();
        }));
  }
  void adopt(stream_protocol::socket s, Gate::Kind kind, const std::string& address) {
    auto conn = std::make_shared<Connection>(std::move(s), daemon, next_id++, gate, kind, address);
    daemon.counters().connections += 1;
    if (auto no = gate.admit(kind, address)) {
      daemon.counters().rejected_connections += 1;
      spdlog::info("connection{} refused: {} ({})", address.empty() ? "" : " from " + address, no->message,
                   no->limit);
      nlohmann::json data{{"limit", no->limit}, {"value", no->value}};
      if (no->retry_after_s > 0) data["retry_after_s"] = no->retry_after_s;
      conn->refuse(
          proto::make_error(nullptr, proto::ErrorCode::limit_exceeded, no->limit + ": " + no->message, data));
      return;
    }
    conn->start();
  }
  void schedule_tick() {
    tick.expires_after(std::chrono::seconds(1));
    tick.async_wait([this](std::error_code ec) {
      if (ec) return;
      if (on_tick) on_tick();
      schedule_tick();
    });
  }
};

Server::Server(Daemon& daemon, const config::DaemonConfig& cfg)
    : impl_(std::make_unique<Impl>(daemon, cfg)) {}
Server::~Server() {
  stop();
  if (impl_->owns_socket_file) {
    std::error_code ec;
    fs::remove(impl_->cfg.socket, ec);
  }
}

void Server::listen(int listen_fd) {
  auto& d = *impl_;
  if (listen_fd >= 0) {
    d.unix_acceptor.assign(asio::local::stream_protocol(), listen_fd);
    spdlog::info("listening on the socket passed by systemd (fd {})", listen_fd);
  } else {
    const fs::path path = d.cfg.socket;
    std::error_code ec;
    if (!path.parent_path().empty()) fs::create_directories(path.parent_path(), ec);
    // A stale socket from a crashed daemon is removed; a live one means another daemon runs.
    if (fs::exists(path)) {
      asio::local::stream_protocol::socket probe(d.io);
      probe.connect(asio::local::stream_protocol::endpoint(path.string()), ec);
      if (!ec) throw std::runtime_error("socket " + path.string() + ": another psfcamd is already listening");
      fs::remove(path, ec);
    }
    d.unix_acceptor.open();
    d.unix_acceptor.bind(asio::local::stream_protocol::endpoint(path.string()), ec);
    if (ec) throw std::runtime_error("socket " + path.string() + ": " + ec.message());
    d.unix_acceptor.listen(asio::socket_base::max_listen_connections);
    ::chmod(path.c_str(), d.cfg.socket_mode);
    d.owns_socket_file = true;
    spdlog::info("listening on {}", path.string());
  }
  d.accept_unix();
  if (d.cfg.tcp_enabled) {
    const auto [host, port] = config::parse_host_port(d.cfg.tcp_listen, "tcp.listen");
    std::error_code ec;
    const auto addr = asio::ip::make_address(host, ec);
    if (ec) throw std::runtime_error("tcp.listen: '" + host + "' is not an IP address");
    asio::ip::tcp::endpoint ep(addr, port);
    d.tcp_acceptor.open(ep.protocol());
    d.tcp_acceptor.set_option(asio::socket_base::reuse_address(true));
    d.tcp_acceptor.bind(ep, ec);
    if (ec) throw std::runtime_error("tcp.listen " + d.cfg.tcp_listen + ": " + ec.message());
    d.tcp_acceptor.listen();
    spdlog::info("listening on tcp {} (token required)", d.cfg.tcp_listen);
    d.accept_tcp();
  }
}

void Server::run(std::function<void()> on_tick) {
  impl_->on_tick = std::move(on_tick);
  impl_->schedule_tick();
  std::thread second([this] { impl_->io.run(); });
  impl_->io.run();
  second.join();
}

void Server::stop() {
  asio::post(impl_->control, [this] {
    std::error_code ec;
    impl_->unix_acceptor.close(ec);
    impl_->tcp_acceptor.close(ec);
    impl_->tick.cancel();
    impl_->io.stop();
  });
}

}  // namespace psfcam::daemon
