#include "psfcam/proto/schema.hpp"

#include <gtest/gtest.h>

using psfcam::proto::apply_defaults;
using psfcam::proto::validate;

TEST(Schema, ReportsTypeRangeEnumAndRequiredWithPaths) {
  const auto schema = nlohmann::json::parse(R"({
    "type": "object", "additionalProperties": false, "required": ["a"],
    "properties": {
      "a": {"type": "integer", "minimum": 1, "maximum": 10},
      "b": {"type": "string", "enum": ["x", "y"]},
      "c": {"type": "object", "properties": {"d": {"type": "number", "exclusiveMinimum": 0}}},
      "e": {"type": "array", "maxItems": 2, "items": {"type": "boolean"}}
    }})");
  EXPECT_FALSE(validate(schema, {{"a", 3}}));
  EXPECT_EQ(validate(schema, nlohmann::json::object(), "cfg")->path, "cfg.a");
  EXPECT_EQ(validate(schema, {{"a", 11}})->path, "a");
  EXPECT_NE(validate(schema, {{"a", 11}})->message.find("<= 10"), std::string::npos);
  EXPECT_EQ(validate(schema, {{"a", 1.5}})->path, "a");
  EXPECT_FALSE(validate(schema, {{"a", 2.0}}));  // an integral float is an integer
  EXPECT_EQ(validate(schema, {{"a", 1}, {"b", "z"}})->path, "b");
  EXPECT_EQ(validate(schema, {{"a", 1}, {"c", {{"d", 0}}}})->path, "c.d");
  EXPECT_EQ(validate(schema, {{"a", 1}, {"e", {true, 1}}})->path, "e[1]");
  EXPECT_EQ(validate(schema, {{"a", 1}, {"e", {true, true, true}}})->path, "e");
  EXPECT_EQ(validate(schema, {{"a", 1}, {"zzz", 1}})->path, "zzz");
}

TEST(Schema, DefaultsFillNestedObjects) {
  const auto schema = nlohmann::json::parse(R"({"type":"object","properties":{
      "x":{"type":"integer","default":4},
      "o":{"type":"object","properties":{"y":{"type":"string","default":"s"}}}}})");
  const auto out = apply_defaults(schema, nlohmann::json::object());
  EXPECT_EQ(out["x"], 4);
  EXPECT_EQ(out["o"]["y"], "s");
  EXPECT_EQ(apply_defaults(schema, {{"x", 9}})["x"], 9);
}

TEST(Schema, OptionalSectionsWithoutDefaultsAreNotInvented) {
  const auto schema = nlohmann::json::parse(R"({"type":"object","properties":{
      "dev":{"type":"object","properties":{"a":{"type":"object","required":["backend"],"properties":{"backend":{"type":"string"}}}}}}})");
  const auto out = apply_defaults(schema, {{"dev", nlohmann::json::object()}});
  EXPECT_FALSE(out["dev"].contains("a"));
}
