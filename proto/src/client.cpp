// Plain POSIX sockets with poll() timeouts: the client is blocking and single-threaded, so it needs
// none of Asio's machinery (the daemon's server side uses Asio).
#include "psfcam/proto/client.hpp"

#include <netdb.h>
#include <poll.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

namespace psfcam::proto {
namespace {

int connect_unix(const std::string& path) {
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  if (path.size() >= sizeof(addr.sun_path)) throw ConnectionError("socket path too long: " + path);
  std::memcpy(addr.sun_path, path.c_str(), path.size() + 1);
  const int fd = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (fd < 0) throw ConnectionError(std::string("socket: ") + std::strerror(errno));
  if (::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof addr) != 0) {
    const int err = errno;
    ::close(fd);
    throw ConnectionError("cannot connect to " + path + ": " + std::strerror(err) + " (is psfcamd running?)");
  }
  return fd;
}

int connect_tcp(const std::string& host, const std::string& port) {
  addrinfo hints{};
  hints.ai_family = AF_UNSPEC;
  hints.ai_socktype = SOCK_STREAM;
  addrinfo* res = nullptr;
  if (const int rc = ::getaddrinfo(host.c_str(), port.c_str(), &hints, &res); rc != 0)
    throw ConnectionError("cannot resolve " + host + ": " + gai_strerror(rc));
  int fd = -1;
  for (addrinfo* a = res; a; a = a->ai_next) {
    fd = ::socket(a->ai_family, a->ai_socktype | SOCK_CLOEXEC, a->ai_protocol);
    if (fd < 0) continue;
    if (::connect(fd, a->ai_addr, a->ai_addrlen) == 0) break;
    ::close(fd);
    fd = -1;
  }
  ::freeaddrinfo(res);
  if (fd < 0) throw ConnectionError("cannot connect to " + host + ":" + port);
  return fd;
}

}  // namespace

std::unique_ptr<Client> Client::connect(const std::string& address) {
  int fd;
  if (address.rfind("tcp:", 0) == 0) {
    const std::string rest = address.substr(4);
    const auto colon = rest.rfind(':');
    if (colon == std::string::npos) throw ConnectionError("expected tcp:HOST:PORT, got " + address);
    fd = connect_tcp(rest.substr(0, colon), rest.substr(colon + 1));
  } else {
    fd = connect_unix(address.rfind("unix:", 0) == 0 ? address.substr(5) : address);
  }
  return std::unique_ptr<Client>(new Client(fd));
}

Client::Client(int fd) : fd_(fd) {}
Client::~Client() {
  if (fd_ >= 0) ::close(fd_);
}

void Client::write_all(const std::string& data) {
  std::size_t done = 0;
  while (done < data.size()) {
    const ssize_t n = ::send(fd_, data.data() + done, data.size() - done, MSG_NOSIGNAL);
    if (n < 0) {
      if (errno == EINTR) continue;
      throw ConnectionError(std::string("send: ") + std::strerror(errno));
    }
    done += static_cast<std::size_t>(n);
  }
}

std::optional<std::string> Client::read_line(std::chrono::milliseconds timeout) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  for (;;) {
    if (auto nl = buf_.find('\n'); nl != std::string::npos) {
      std::string line = buf_.substr(0, nl);
      buf_.erase(0, nl + 1);
      return line;
    }
    const auto left =
        std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
    if (left.count() <= 0) return std::nullopt;
    pollfd p{fd_, POLLIN, 0};
    const int rc = ::poll(&p, 1, static_cast<int>(left.count()));
    if (rc < 0) {
      if (errno == EINTR) continue;
      throw ConnectionError(std::string("poll: ") + std::strerror(errno));
    }
    if (rc == 0) return std::nullopt;
    char tmp[65536];
    const ssize_t n = ::recv(fd_, tmp, sizeof tmp, 0);
    if (n == 0) throw ConnectionError("the daemon closed the connection");
    if (n < 0) {
      if (errno == EINTR) continue;
      throw ConnectionError(std::string("recv: ") + std::strerror(errno));
    }
    buf_.append(tmp, static_cast<std::size_t>(n));
  }
}

std::string Client::call_raw(const std::string& line, std::chrono::milliseconds timeout) {
  write_all(line.back() == '\n' ? line : line + "\n");
  auto reply = read_line(timeout);
  if (!reply) throw ConnectionError("no reply within " + std::to_string(timeout.count()) + " ms");
  return *reply;
}

nlohmann::json Client::call(const std::string& method, const nlohmann::json& params,
                            std::chrono::milliseconds timeout) {
  const std::int64_t id = next_id_++;
  nlohmann::json req{{"jsonrpc", "2.0"}, {"id", id}, {"method", method}, {"params", params}};
  write_all(req.dump() + "\n");
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  for (;;) {
    const auto left =
        std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
    auto line = read_line(std::max(left, std::chrono::milliseconds(0)));
    if (!line) throw ConnectionError(method + ": no reply within " + std::to_string(timeout.count()) + " ms");
    nlohmann::json j = nlohmann::json::parse(*line, nullptr, false);
    if (j.is_discarded() || !j.is_object()) throw ConnectionError("the daemon sent a line that is not JSON");
    if (!j.contains("id")) {
      notifications_.push_back(j);
      continue;
    }
    if (j["id"] != id) continue;  // a late reply to an earlier, timed-out call
    if (j.contains("error")) {
      const auto& e = j["error"];
      throw RpcError(static_cast<ErrorCode>(e.value("code", -32603)),
                     e.value("message", std::string("error")), e.value("data", nlohmann::json::object()));
    }
    return j.value("result", nlohmann::json());
  }
}

std::optional<nlohmann::json> Client::next_notification(std::chrono::milliseconds timeout) {
  if (!notifications_.empty()) {
    auto n = notifications_.front();
    notifications_.pop_front();
    return n;
  }
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  for (;;) {
    const auto left =
        std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
    if (left.count() <= 0) return std::nullopt;
    auto line = read_line(left);
    if (!line) return std::nullopt;
    nlohmann::json j = nlohmann::json::parse(*line, nullptr, false);
    if (!j.is_discarded() && j.is_object() && !j.contains("id")) return j;
  }
}

}  // namespace psfcam::proto
