#include "psfcam/proto/protocol.hpp"

#include <gtest/gtest.h>

using namespace psfcam::proto;

namespace {
ErrorCode code_of(const std::string& line) {
  try {
    nlohmann::json id;
    auto r = parse_request(line, &id);
    validate_params(r.method, r.params);
  } catch (const RpcError& e) {
    return e.code();
  }
  return static_cast<ErrorCode>(0);
}
std::string field_of(const std::string& method, const nlohmann::json& params) {
  try {
    validate_params(method, params);
  } catch (const RpcError& e) {
    return e.data().value("field", "");
  }
  return "";
}
}  // namespace

TEST(Protocol, ParsesAValidRequest) {
  auto r = parse_request(R"({"jsonrpc":"2.0","id":7,"method":"system.status","params":{}})");
  EXPECT_EQ(r.id, 7);
  EXPECT_EQ(r.method, "system.status");
  EXPECT_FALSE(r.is_notification);
}

TEST(Protocol, RequestWithoutIdIsANotification) {
  auto r = parse_request(R"({"jsonrpc":"2.0","method":"system.status"})");
  EXPECT_TRUE(r.is_notification);
  EXPECT_TRUE(r.params.is_object());
}

TEST(Protocol, RejectsMalformedInputWithTheRightCode) {
  EXPECT_EQ(code_of("{not json"), ErrorCode::parse_error);
  EXPECT_EQ(code_of("[1,2]"), ErrorCode::invalid_request);
  EXPECT_EQ(code_of(R"({"id":1,"method":"system.status"})"), ErrorCode::invalid_request);
  EXPECT_EQ(code_of(R"({"jsonrpc":"2.0","id":1,"method":5})"), ErrorCode::invalid_request);
  EXPECT_EQ(code_of(R"({"jsonrpc":"2.0","id":{},"method":"system.status"})"), ErrorCode::invalid_request);
  EXPECT_EQ(code_of(R"({"jsonrpc":"2.0","id":1,"method":"no.such"})"), ErrorCode::method_not_found);
  EXPECT_EQ(code_of(R"({"jsonrpc":"2.0","id":1,"method":"system.status","params":[1]})"),
            ErrorCode::invalid_params);
}

TEST(Protocol, InvalidRequestKeepsTheIdForTheReply) {
  nlohmann::json id;
  EXPECT_THROW(parse_request(R"({"jsonrpc":"1.0","id":"abc","method":"x"})", &id), RpcError);
  EXPECT_EQ(id, "abc");
}

TEST(Protocol, ParamErrorsNameTheField) {
  EXPECT_EQ(field_of("device.describe", nlohmann::json::object()), "params.name");
  EXPECT_EQ(field_of("device.describe", {{"name", 3}}), "params.name");
  EXPECT_EQ(field_of("session.read", {{"session", "s"}, {"file", "f"}, {"length", 0}}), "params.length");
  EXPECT_EQ(field_of("session.read", {{"session", "s"}, {"file", "f"}, {"bogus", 1}}), "params.bogus");
  EXPECT_EQ(field_of("capture.start", {{"mode", "nonsense"}}), "params.mode");
  EXPECT_EQ(field_of("events.subscribe", {{"events", {"state", "nope"}}}), "params.events[1]");
}

TEST(Protocol, DefaultsAreApplied) {
  auto p = validate_params("session.read", {{"session", "s"}, {"file", "f"}});
  EXPECT_EQ(p["offset"], 0);
  EXPECT_EQ(p["length"], 262144);
}

TEST(Protocol, ErrorReplyCarriesCodeNameAndData) {
  auto line = make_error(3, ErrorCode::busy, "busy now", {{"job", "job-1"}});
  auto j = nlohmann::json::parse(line);
  EXPECT_EQ(j["id"], 3);
  EXPECT_EQ(j["error"]["code"], -32000);
  EXPECT_EQ(j["error"]["data"]["name"], "busy");
  EXPECT_EQ(j["error"]["data"]["job"], "job-1");
  EXPECT_EQ(line.back(), '\n');
}

TEST(LineFramer, SplitsLinesAcrossReads) {
  LineFramer f(64);
  std::vector<LineFramer::Item> out;
  f.feed("{\"a\":1}\n{\"b\"", out);
  ASSERT_EQ(out.size(), 1u);
  f.feed(":2}\r\n\n", out);
  ASSERT_EQ(out.size(), 2u);
  EXPECT_EQ(out[0].line, "{\"a\":1}");
  EXPECT_EQ(out[1].line, "{\"b\":2}");
}

TEST(LineFramer, OversizedLineIsReportedOnceAndTheStreamRecovers) {
  LineFramer f(16);
  std::vector<LineFramer::Item> out;
  f.feed(std::string(10, 'x'), out);
  f.feed(std::string(10, 'y'), out);   // over the limit, no newline yet
  f.feed(std::string(100, 'z'), out);  // still the same line: discarded silently
  f.feed("tail\nok\n", out);
  ASSERT_EQ(out.size(), 2u);
  EXPECT_TRUE(out[0].oversized);
  EXPECT_EQ(out[1].line, "ok");
  EXPECT_FALSE(out[1].oversized);
}

TEST(Base64, RoundTripsEveryLength) {
  std::string s;
  for (int n = 0; n < 40; ++n) {
    EXPECT_EQ(base64_decode(base64_encode(s)), s);
    s.push_back(static_cast<char>(n * 37));
  }
  EXPECT_EQ(base64_encode("foob"), "Zm9vYg==");
  EXPECT_THROW(base64_decode("abc"), std::invalid_argument);
  EXPECT_THROW(base64_decode("ab!d"), std::invalid_argument);
}

TEST(Protocol, EveryErrorCodeIsInTheSchema) {
  const auto& errors = method_schema()["errors"];
  for (auto c : all_error_codes()) {
    const std::string key = std::to_string(static_cast<int>(c));
    ASSERT_TRUE(errors.contains(key)) << key;
    EXPECT_EQ(errors[key]["name"], std::string(to_string(c)));
  }
  EXPECT_EQ(errors.size(), all_error_codes().size());
}
