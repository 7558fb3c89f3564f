// Request parsing under ParseLimits: hostile lines are refused while they are parsed, with
// limit_exceeded naming the limit, and nothing deep is ever built, copied or destroyed.
#include <gtest/gtest.h>

#include <string>
#include <vector>

#include "psfcam/proto/protocol.hpp"

using namespace psfcam::proto;

namespace {

std::string with_params(const std::string& params) {
  return R"({"jsonrpc":"2.0","id":1,"method":"system.status","params":)" + params + "}";
}

std::string nested_arrays(std::size_t depth) { return std::string(depth, '[') + std::string(depth, ']'); }

// The limit a line breaks ("" when it parses).
std::string limit_of(const std::string& line, const ParseLimits& limits = {}) {
  try {
    (void)parse_request(line, nullptr, limits);
  } catch (const RpcError& e) {
    EXPECT_EQ(e.code(), ErrorCode::limit_exceeded) << e.what();
    return e.data().value("limit", "");
  }
  return "";
}

}  // namespace

TEST(ParseLimits, TheReportedCrashLineIsRefusedWithMaxDepth) {
  // 140 000 nested arrays (280 kB, under the 1 MiB message limit) used to overflow the stack.
  const std::string line = with_params("{\"a\":" + nested_arrays(140000) + "}");
  ASSERT_LT(line.size(), kDefaultMaxMessageBytes);
  nlohmann::json id;
  try {
    (void)parse_request(line, &id);
    FAIL() << "a 140000-deep request was accepted";
  } catch (const RpcError& e) {
    EXPECT_EQ(e.code(), ErrorCode::limit_exceeded);
    EXPECT_EQ(e.data()["limit"], "max_depth");
    EXPECT_EQ(e.data()["value"], 64);
    EXPECT_NE(std::string(e.what()).find("max_depth"), std::string::npos);
  }
  EXPECT_EQ(id, 1) << "the id read before the deep value is kept for the reply";
}

TEST(ParseLimits, DepthCountsTheRequestObjectAsLevelOne) {
  // request (1) > params (2) > "a" array (3) > 61 more arrays = 64 levels: allowed.
  EXPECT_EQ(limit_of(with_params("{\"a\":" + nested_arrays(62) + "}")), "");
  EXPECT_EQ(limit_of(with_params("{\"a\":" + nested_arrays(63) + "}")), "max_depth");
  ParseLimits tight;
  tight.max_depth = 3;
  EXPECT_EQ(limit_of(with_params(R"({"a":[1]})"), tight), "");
  EXPECT_EQ(limit_of(with_params(R"({"a":[[1]]})"), tight), "max_depth");
  EXPECT_EQ(limit_of(with_params(R"({"a":{"b":{}}})"), tight), "max_depth");
}

TEST(ParseLimits, ArrayLengthIsLimitedPerArray) {
  ParseLimits l;
  l.max_array_length = 4;
  EXPECT_EQ(limit_of(with_params(R"({"a":[1,2,3,4],"b":[[1,2,3,4],[5,6,7,8]]})"), l), "");
  EXPECT_EQ(limit_of(with_params(R"({"a":[1,2,3,4,5]})"), l), "max_array_length");
  EXPECT_EQ(limit_of(with_params(R"({"a":[[],[],{},[],"x"]})"), l), "max_array_length");
}

TEST(ParseLimits, ObjectMembersAreCountedOverTheWholeRequest) {
  ParseLimits l;
  l.max_keys = 6;  // jsonrpc, id, method, params + 2
  EXPECT_EQ(limit_of(with_params(R"({"a":1,"b":2})"), l), "");
  EXPECT_EQ(limit_of(with_params(R"({"a":{"b":{"c":1}}})"), l), "max_keys");
}

TEST(ParseLimits, StringsAndKeysAreLimitedInBytes) {
  ParseLimits l;
  l.max_string_bytes = 16;  // "system.status" is 13
  EXPECT_EQ(limit_of(with_params(R"({"a":"0123456789abcdef"})"), l), "");
  EXPECT_EQ(limit_of(with_params(R"({"a":"0123456789abcdefg"})"), l), "max_string_bytes");
  EXPECT_EQ(limit_of(with_params(R"({"0123456789abcdefg":1})"), l), "max_string_bytes");
}

TEST(ParseLimits, DefaultsAdmitEveryOrdinaryRequest) {
  const ParseLimits d;
  EXPECT_EQ(d.max_depth, 64);
  EXPECT_EQ(d.max_keys, 10000u);
  EXPECT_EQ(d.max_array_length, 100000u);
  EXPECT_EQ(d.max_string_bytes, 65536u);
  // A 256 x 256 aperture pattern given inline.
  std::string rows = "[";
  for (int r = 0; r < 256; ++r) {
    rows += r ? ",[" : "[";
    for (int c = 0; c < 256; ++c) rows += c ? ",0.5" : "0.5";
    rows += "]";
  }
  rows += "]";
  EXPECT_EQ(limit_of(R"({"jsonrpc":"2.0","id":1,"method":"aperture.upload","params":{"slot":0,"pattern":)" +
                     rows + "}}"),
            "");
}

TEST(ParseLimits, HugeNumbersAreAParseErrorOrANumberNotACrash) {
  for (const std::string& num : std::vector<std::string>{"1e999999", "-1e400", std::string(5000, '9'),
                                                         "0." + std::string(5000, '1')}) {
    try {
      const auto r = parse_request(with_params("{\"a\":" + num + "}"));
      EXPECT_TRUE(r.params["a"].is_number()) << num.substr(0, 20);
    } catch (const RpcError& e) {
      EXPECT_EQ(e.code(), ErrorCode::parse_error) << num.substr(0, 20);
    }
  }
}

TEST(ParseLimits, ALimitBreakBeforeTheIdLeavesItNull) {
  ParseLimits l;
  l.max_depth = 2;
  nlohmann::json id = "unset";
  EXPECT_THROW(parse_request(R"({"params":{"a":[1]},"id":5,"jsonrpc":"2.0","method":"x"})", &id, l),
               RpcError);
  EXPECT_EQ(id, "unset");
}

TEST(ParseLimits, AnArrayOfEmptyObjectsAtTheLengthLimitParses) {
  // 100 000 `{}` in one array: within every default limit, and parsed in one linear pass (the
  // callback parser this replaced took quadratic time on it).
  std::string arr = "[";
  for (int i = 0; i < 100000; ++i) arr += i ? ",{}" : "{}";
  arr += "]";
  const auto r = parse_request(with_params("{\"a\":" + arr + "}"));
  EXPECT_EQ(r.params["a"].size(), 100000u);
  EXPECT_EQ(limit_of(with_params("{\"a\":" + arr.substr(0, arr.size() - 1) + ",{}]}")), "max_array_length");
}

TEST(ParseLimits, OnlyTheRequestObjectsOwnIdIsReportedOnALimitBreak) {
  ParseLimits l;
  l.max_array_length = 1;
  nlohmann::json id = "unset";
  EXPECT_THROW(
      parse_request(R"({"id":"top","params":{"id":"inner","a":[1,2]},"jsonrpc":"2.0","method":"x"})", &id, l),
      RpcError);
  EXPECT_EQ(id, "top");
  id = "unset";
  EXPECT_THROW(
      parse_request(R"({"params":{"id":"inner","a":[1,2]},"id":7,"jsonrpc":"2.0","method":"x"})", &id, l),
      RpcError);
  EXPECT_EQ(id, "unset");
}

TEST(ConstantTimeEqual, ComparesContentAndLength) {
  EXPECT_TRUE(constant_time_equal("0123456789abcdef", "0123456789abcdef"));
  EXPECT_FALSE(constant_time_equal("0123456789abcdef", "0123456789abcdeF"));
  EXPECT_FALSE(constant_time_equal("0123456789abcdef", "0123456789abcde"));
  EXPECT_FALSE(constant_time_equal("0123456789abcdef", "0123456789abcdef0"));
  EXPECT_FALSE(constant_time_equal("0123456789abcdef", ""));
  EXPECT_FALSE(constant_time_equal("abc", std::string("abc\0", 4)));
  EXPECT_TRUE(constant_time_equal("", ""));
}
