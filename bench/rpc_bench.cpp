// system.status round trip under load: N concurrent clients × M calls each against a running
// psfcamd (bench/run.sh starts one). Prints p50/p90/p99/max in microseconds and the throughput.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <thread>
#include <vector>

#include "psfcam/proto/client.hpp"

int main(int argc, char** argv) {
  if (argc < 2) {
    std::fprintf(stderr, "usage: rpc_bench SOCKET [CLIENTS=50] [CALLS=200]\n");
    return 2;
  }
  const std::string sock = argv[1];
  const int clients = argc > 2 ? std::atoi(argv[2]) : 50;
  const int calls = argc > 3 ? std::atoi(argv[3]) : 200;
  std::vector<std::vector<double>> lat(static_cast<std::size_t>(clients));
  std::vector<std::thread> threads;
  int failures = 0;
  const auto t0 = std::chrono::steady_clock::now();
  for (int c = 0; c < clients; ++c) {
    threads.emplace_back([&, c] {
      try {
        auto cl = psfcam::proto::Client::connect(sock);
        auto& v = lat[static_cast<std::size_t>(c)];
        v.reserve(static_cast<std::size_t>(calls));
        for (int i = 0; i < calls; ++i) {
          const auto a = std::chrono::steady_clock::now();
          cl->call("system.status");
          v.push_back(
              std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now() - a).count());
        }
      } catch (const std::exception& e) {
        std::fprintf(stderr, "client %d: %s\n", c, e.what());
        ++failures;
      }
    });
  }
  for (auto& t : threads) t.join();
  const double wall = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::vector<double> all;
  for (auto& v : lat) all.insert(all.end(), v.begin(), v.end());
  std::sort(all.begin(), all.end());
  if (all.empty()) return 1;
  auto q = [&](double p) { return all[static_cast<std::size_t>(p * static_cast<double>(all.size() - 1))]; };
  std::printf(
      "| system.status round trip, %d clients x %d calls | p50 %.0f us | p90 %.0f us | p99 %.0f us | max "
      "%.0f us | %.0f calls/s | failures %d |\n",
      clients, calls, q(0.5), q(0.9), q(0.99), all.back(), static_cast<double>(all.size()) / wall, failures);
  return failures ? 1 : 0;
}
