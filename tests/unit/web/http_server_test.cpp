#include "psfcam/web/http_server.hpp"

#include <arpa/inet.h>
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <string>
#include <thread>
#include <vector>

using namespace psfcam::web;
namespace fs = std::filesystem;

namespace {

// Sends `request` to 127.0.0.1:port and returns everything the server sends until it closes (or 5 s).
std::string roundtrip(unsigned short port, const std::string& request) {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(port);
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  timeval tv{5, 0};
  ::setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
  if (::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof addr) != 0) {
    ::close(fd);
    return "";
  }
  for (std::size_t sent = 0; sent < request.size();) {
    const ssize_t n = ::send(fd, request.data() + sent, request.size() - sent, MSG_NOSIGNAL);
    if (n <= 0) break;
    sent += static_cast<std::size_t>(n);
  }
  ::shutdown(fd, SHUT_WR);  // the request is complete: the server may close once it has answered
  std::string out;
  char buf[4096];
  for (ssize_t n; (n = ::recv(fd, buf, sizeof buf, 0)) > 0;) out.append(buf, static_cast<std::size_t>(n));
  ::close(fd);
  return out;
}

std::string get(unsigned short port, const std::string& target,
                const std::string& extra = "Connection: close\r\n") {
  return roundtrip(port, "GET " + target + " HTTP/1.1\r\nHost: 127.0.0.1:" + std::to_string(port) + "\r\n" +
                             extra + "\r\n");
}

int status_of(const std::string& response) {
  return response.size() > 12 ? std::stoi(response.substr(9, 3)) : 0;
}

class EchoPeer : public RpcPeer {
 public:
  std::string handle(const std::string& m) override { return "{\"echo\":" + m + "}\n"; }
};

struct Served {
  fs::path root = fs::temp_directory_path() / ("psfcam-http-" + std::to_string(::getpid()));
  std::unique_ptr<HttpServer> server;
  explicit Served(bool with_rpc = false, std::size_t max_message = 1 << 20) {
    fs::create_directories(root / "s1");
    std::ofstream(root / "s1" / "meta.json") << R"({"mode":"sweep","status":"complete","frames":[]})";
    HttpOptions o;
    o.listen = "127.0.0.1:0";
    o.sessions_root = root;
    o.max_message_bytes = max_message;
    fs::create_directories(root / "charts");
    std::ofstream(root / "charts" / "a.png", std::ios::binary)
        << std::string("\x89PNG\r\n\x1a\n", 8) << "png";
    o.charts_dir = root / "charts";
    if (with_rpc) o.rpc = [](auto) { return std::make_unique<EchoPeer>(); };
    server = std::make_unique<HttpServer>(o);
    server->start();
  }
  ~Served() {
    server.reset();
    fs::remove_all(root);
  }
  unsigned short port() const { return server->port(); }
};

const char* kUpgrade =
    "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: "
    "dGhlIHNhbXBsZSBub25jZQ==\r\n";

}  // namespace

TEST(HttpServer, ServesTheEmbeddedPageAtTheRootWithAClosedPolicy) {
  Served s;
  const std::string r = get(s.port(), "/");
  EXPECT_EQ(status_of(r), 200);
  EXPECT_NE(r.find("<title>psfcam viewer</title>"), std::string::npos);
  EXPECT_NE(r.find("Content-Security-Policy: default-src 'none'"), std::string::npos);
  EXPECT_EQ(r.find("Access-Control-Allow-Origin"), std::string::npos);
  EXPECT_EQ(status_of(get(s.port(), "/app.js")), 200);
  EXPECT_EQ(status_of(get(s.port(), "/nothing.js")), 404);
}

TEST(HttpServer, ServesTheSessionView) {
  Served s;
  const std::string r = get(s.port(), "/api/sessions");
  EXPECT_EQ(status_of(r), 200);
  EXPECT_NE(r.find("\"session\":\"s1\""), std::string::npos);
}

TEST(HttpServer, RefusesPathTraversal) {
  Served s;
  std::ofstream(s.root / "secret.json") << "{}";
  for (const char* target :
       {"/../secret.json", "/api/sessions/s1/../../secret.json", "/api/sessions/%2e%2e/secret.json",
        "/api/sessions/s1/files/..%2f..%2fsecret.json", "/api/sessions/s1/files/..\\meta.json"}) {
    const std::string r = get(s.port(), target);
    EXPECT_EQ(status_of(r), 400) << target;
    EXPECT_NE(r.find("\"field\":\"path\""), std::string::npos) << target;
  }
}

// Under /api/charts a refused path (one the route refuses for every resource) and a missing chart
// get one and the same reply.
TEST(HttpServer, ServesChartsAndRefusesTheRestAsNotFound) {
  Served s;
  const std::string ok = get(s.port(), "/api/charts/a.png");
  EXPECT_EQ(status_of(ok), 200);
  EXPECT_NE(ok.find("Content-Type: image/png"), std::string::npos);
  EXPECT_NE(get(s.port(), "/api/charts").find("\"url\":\"/api/charts/a.png\""), std::string::npos);
  const auto body = [](const std::string& r) { return r.substr(r.find("\r\n\r\n")); };
  const std::string missing = get(s.port(), "/api/charts/b.png");
  EXPECT_EQ(status_of(missing), 404);
  for (const char* target : {"/api/charts/../s1/meta.json", "/api/charts/%2e%2e%2fs1%2fmeta.json",
                             "/api/charts/..\\a.png", "/api/charts/a.png/../a.png"}) {
    const std::string r = get(s.port(), target);
    EXPECT_EQ(status_of(r), 404) << target;
    EXPECT_EQ(body(r), body(missing)) << target;
  }
}

TEST(HttpServer, RefusesAnOversizedHeader) {
  Served s;
  const std::string r = get(s.port(), "/api/sessions?" + std::string(20000, 'a'));
  EXPECT_EQ(status_of(r), 431);
  EXPECT_NE(r.find("max_header_bytes"), std::string::npos);
}

TEST(HttpServer, RefusesAnOversizedBody) {
  Served s(false, 4096);
  const std::string r =
      roundtrip(s.port(), "GET /api/sessions HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 100000\r\n\r\n" +
                              std::string(10000, 'x'));
  EXPECT_EQ(status_of(r), 413);
}

TEST(HttpServer, RefusesMethodsOtherThanGetWithoutCorsHeaders) {
  Served s;
  for (const char* m : {"POST", "OPTIONS", "PUT", "DELETE"}) {
    const std::string r = roundtrip(s.port(), std::string(m) +
                                                  " /api/sessions HTTP/1.1\r\nHost: 127.0.0.1\r\nOrigin: "
                                                  "http://evil.example\r\nContent-Length: 0\r\n\r\n");
    EXPECT_EQ(status_of(r), 405) << m;
    EXPECT_EQ(r.find("Access-Control"), std::string::npos) << m;
  }
}

TEST(HttpServer, OnALoopbackBindAnotherHostNameIsRefused) {
  Served s;
  const std::string r =
      roundtrip(s.port(), "GET / HTTP/1.1\r\nHost: rebound.example:8080\r\nConnection: close\r\n\r\n");
  EXPECT_EQ(status_of(r), 421);
  EXPECT_EQ(status_of(roundtrip(s.port(), "GET / HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")),
            200);
}

TEST(HttpServer, WebSocketUpgradeNeedsTheSameOrigin) {
  Served s(true);
  const std::string host = "127.0.0.1:" + std::to_string(s.port());
  const std::string foreign = get(s.port(), "/ws", std::string(kUpgrade) + "Origin: http://evil.example\r\n");
  EXPECT_EQ(status_of(foreign), 403);
  EXPECT_NE(foreign.find("origin"), std::string::npos);
  const std::string same = get(s.port(), "/ws", std::string(kUpgrade) + "Origin: http://" + host + "\r\n");
  EXPECT_EQ(status_of(same), 101);
}

TEST(HttpServer, NoWebSocketWithoutAnRpcPeer) {
  Served s(false);
  EXPECT_EQ(status_of(get(s.port(), "/ws", kUpgrade)), 404);
}

TEST(HttpServer, LoopbackAddressesAreRecognised) {
  EXPECT_TRUE(is_loopback_address("127.0.0.1"));
  EXPECT_TRUE(is_loopback_address("127.8.0.1"));
  EXPECT_TRUE(is_loopback_address("::1"));
  EXPECT_FALSE(is_loopback_address("0.0.0.0"));
  EXPECT_FALSE(is_loopback_address("192.168.1.2"));
  EXPECT_THROW(is_loopback_address("localhost"), std::runtime_error);
}

// stop() with an idle WebSocket open and HTTP requests arriving: every connection is closed and
// stop() returns well within its grace period, each time (the acceptor's close and its accept
// handler share a strand, so the handler never re-arms a half-closed acceptor).
TEST(HttpServer, StopsPromptlyWithConnectionsOpenAndArriving) {
  for (int i = 0; i < 20; ++i) {
    auto s = std::make_unique<Served>(true);
    const unsigned short port = s->port();
    std::atomic<bool> done{false};
    std::vector<std::thread> clients;
    clients.emplace_back([&] {  // one WebSocket, opened and left idle
      const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
      sockaddr_in addr{};
      addr.sin_family = AF_INET;
      addr.sin_port = htons(port);
      addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
      if (::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof addr) == 0) {
        const std::string req =
            "GET /ws HTTP/1.1\r\nHost: 127.0.0.1:" + std::to_string(port) + "\r\n" + kUpgrade + "\r\n";
        ::send(fd, req.data(), req.size(), MSG_NOSIGNAL);
        char buf[512];
        ::recv(fd, buf, sizeof buf, 0);
        while (!done) std::this_thread::sleep_for(std::chrono::milliseconds(1));
      }
      ::close(fd);
    });
    for (int c = 0; c < 2; ++c)
      clients.emplace_back([&] {
        while (!done) get(port, "/api/sessions", "");  // keep-alive: the server closes it at stop
      });
    std::this_thread::sleep_for(std::chrono::milliseconds(5 + 5 * (i % 4)));
    const auto t0 = std::chrono::steady_clock::now();
    s.reset();
    const double stop_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    done = true;
    for (auto& t : clients) t.join();
    EXPECT_LT(stop_s, 3.0) << "stop " << i;
  }
}
