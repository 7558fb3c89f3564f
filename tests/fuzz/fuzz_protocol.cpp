// Fuzzes the daemon's request path short of dispatch: framing (size limit), JSON-RPC parsing, and
// parameter validation against every method's schema. Nothing may crash or hang; every input
// either parses or yields an RpcError. The whole input is also parsed as one line (up to the
// daemon's 1 MiB message limit), so large seeds such as the 140 000-deep request that
// scripts/run-fuzzers.sh writes into the corpus reach the parser.
#include <cstddef>
#include <cstdint>
#include <string_view>

#include "psfcam/proto/protocol.hpp"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace psfcam::proto;
  const std::string_view bytes(reinterpret_cast<const char*>(data), size);
  LineFramer framer(4096);
  std::vector<LineFramer::Item> items;
  // Feed in two pieces to exercise lines split across reads.
  framer.feed(bytes.substr(0, size / 2), items);
  framer.feed(bytes.substr(size / 2), items);
  for (const auto& item : items) {
    if (item.oversized) continue;
    try {
      nlohmann::json id;
      Request r = parse_request(item.line, &id);
      (void)validate_params(r.method, r.params);
    } catch (const RpcError&) {
    }
  }
  if (size <= kDefaultMaxMessageBytes) {
    try {
      nlohmann::json id;
      Request r = parse_request(bytes, &id);
      (void)validate_params(r.method, r.params);
    } catch (const RpcError&) {
    }
  }
  try {
    (void)base64_decode(bytes);
  } catch (const std::invalid_argument&) {
  }
  return 0;
}
