#include "psfcam/daemon/server.hpp"

#include <spdlog/spdlog.h>
#include <sys/stat.h>

#include <asio.hpp>
#include <deque>
#include <filesystem>
#include <thread>

#include "psfcam/proto/protocol.hpp"

namespace psfcam::daemon {
namespace fs = std::filesystem;
using asio::generic::stream_protocol;

namespace {

constexpr std::size_t kMaxQueuedBytes = 16u << 20;  // per connection, before events are dropped

class Connection : public std::enable_shared_from_this<Connection> {
 public:
  Connection(stream_protocol::socket socket, Daemon& daemon, std::uint64_t id, bool tcp, std::size_t max_bytes,
             std::function<void()> on_close)
      : socket_(std::move(socket)), strand_(asio::make_strand(socket_.get_executor())), daemon_(daemon),
        framer_(max_bytes), on_close_(std::move(on_close)) {
    info_.id = id;
    info_.tcp = tcp;
    info_.authenticated = !tcp;
  }

  void start() {
    std::weak_ptr<Connection> weak = shared_from_this();
    info_.sink = [weak](const std::string& line) {
      if (auto self = weak.lock()) asio::post(self->strand_, [self, line] { self->enqueue(line, /*droppable=*/true); });
    };
    read();
  }

  // Sends one line and closes (used to refuse a connection).
  void refuse(const std::string& line) {
    auto self = shared_from_this();
    auto buf = std::make_shared<std::string>(line);
    asio::async_write(socket_, asio::buffer(*buf), [self, buf](std::error_code, std::size_t) {
      std::error_code ec;
      self->socket_.shutdown(stream_protocol::socket::shutdown_both, ec);
      self->socket_.close(ec);
    });
  }

 private:
  void read() {
    auto self = shared_from_this();
    socket_.async_read_some(asio::buffer(buf_), asio::bind_executor(strand_, [self](std::error_code ec, std::size_t n) {
                              if (ec) return self->close();
                              self->on_data(n);
                            }));
  }

  void on_data(std::size_t n) {
    items_.clear();
    framer_.feed(std::string_view(buf_.data(), n), items_);
    for (auto& item : items_) {
      if (item.oversized) {
        daemon_.counters().errors += 1;
        enqueue(proto::make_error(nullptr, proto::ErrorCode::invalid_request,
                                  "max_message_bytes: the message is longer than " + std::to_string(framer_.max_bytes()) +
                                      " bytes and was discarded",
                                  {{"limit", "max_message_bytes"}, {"value", framer_.max_bytes()}}),
                false);
        continue;
      }
      std::string reply = daemon_.handle(item.line, info_);
      if (!reply.empty()) enqueue(std::move(reply), false);
    }
    if (!closed_) read();
  }

  void enqueue(std::string line, bool droppable) {
    if (closed_) return;
    if (droppable && queued_bytes_ > kMaxQueuedBytes) {
      daemon_.counters().events_dropped += 1;
      return;
    }
    queued_bytes_ += line.size();
    out_.push_back(std::move(line));
    if (!writing_) write();
  }

  void write() {
    writing_ = true;
    auto self = shared_from_this();
    asio::async_write(socket_, asio::buffer(out_.front()), asio::bind_executor(strand_, [self](std::error_code ec, std::size_t) {
                        self->queued_bytes_ -= self->out_.front().size();
                        self->out_.pop_front();
                        if (ec) return self->close();
                        if (!self->out_.empty()) self->write();
                        else self->writing_ = false;
                      }));
  }

  void close() {
    if (closed_) return;
    closed_ = true;
    daemon_.client_disconnected(info_);
    std::error_code ec;
    socket_.close(ec);
    if (on_close_) on_close_();
  }

  stream_protocol::socket socket_;
  asio::strand<asio::any_io_executor> strand_;
  Daemon& daemon_;
  proto::LineFramer framer_;
  std::vector<proto::LineFramer::Item> items_;
  std::array<char, 65536> buf_{};
  std::deque<std::string> out_;
  std::size_t queued_bytes_ = 0;
  bool writing_ = false;
  bool closed_ = false;
  ClientInfo info_;
  std::function<void()> on_close_;
};

}  // namespace

struct Server::Impl {
  Daemon& daemon;
  const config::DaemonConfig& cfg;
  asio::io_context io;
  asio::local::stream_protocol::acceptor unix_acceptor{io};
  asio::ip::tcp::acceptor tcp_acceptor{io};
  asio::steady_timer tick{io};
  std::function<void()> on_tick;
  std::atomic<std::uint64_t> next_id{1};
  std::atomic<int> active{0};
  bool owns_socket_file = false;

  Impl(Daemon& d, const config::DaemonConfig& c) : daemon(d), cfg(c) {}

  void accept_unix() {
    unix_acceptor.async_accept([this](std::error_code ec, asio::local::stream_protocol::socket s) {
      if (!ec) adopt(stream_protocol::socket(std::move(s)), false);
      if (unix_acceptor.is_open()) accept_unix();
    });
  }
  void accept_tcp() {
    tcp_acceptor.async_accept([this](std::error_code ec, asio::ip::tcp::socket s) {
      if (!ec) adopt(stream_protocol::socket(std::move(s)), true);
      if (tcp_acceptor.is_open()) accept_tcp();
    });
  }
  void adopt(stream_protocol::socket s, bool tcp) {
    auto conn = std::make_shared<Connection>(std::move(s), daemon, next_id++, tcp, cfg.limits.max_message_bytes, [this] {
      --active;
      daemon.clients() = static_cast<std::size_t>(active.load());
    });
    daemon.counters().connections += 1;
    if (active.load() >= cfg.limits.max_clients) {
      daemon.counters().rejected_connections += 1;
      conn->refuse(proto::make_error(nullptr, proto::ErrorCode::limit_exceeded,
                                     "max_clients: " + std::to_string(cfg.limits.max_clients) + " clients are connected already",
                                     {{"limit", "max_clients"}, {"value", cfg.limits.max_clients}}));
      return;
    }
    ++active;
    daemon.clients() = static_cast<std::size_t>(active.load());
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

Server::Server(Daemon& daemon, const config::DaemonConfig& cfg) : impl_(std::make_unique<Impl>(daemon, cfg)) {}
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
  asio::post(impl_->io, [this] {
    std::error_code ec;
    impl_->unix_acceptor.close(ec);
    impl_->tcp_acceptor.close(ec);
    impl_->tick.cancel();
    impl_->io.stop();
  });
}

}  // namespace psfcam::daemon
