// The daemon's method table and proto/schema/methods.json name the same methods: a method added to
// the schema without a handler (or the reverse) fails here, not at a client.
#include <gtest/gtest.h>

#include <set>
#include <string>

#include "psfcam/daemon/daemon.hpp"
#include "psfcam/proto/schema.hpp"

namespace psfcam::daemon {
namespace {

TEST(MethodTable, HandlesExactlyTheMethodsOfTheSchema) {
  std::set<std::string> schema, table;
  for (const auto& [name, spec] : proto::method_schema()["methods"].items()) schema.insert(name);
  for (const auto& [name, method] : Daemon::methods()) {
    table.insert(name);
    EXPECT_NE(method.handler, nullptr) << name;
  }
  EXPECT_EQ(table, schema);
}

TEST(MethodTable, OnlyTheFileReadingMethodsRunOnThePool) {
  std::set<std::string> pooled;
  for (const auto& [name, method] : Daemon::methods())
    if (method.on_pool) pooled.insert(name);
  EXPECT_EQ(pooled, (std::set<std::string>{"session.read", "pipeline.refocus", "aperture.evaluate"}));
  EXPECT_TRUE(Daemon::runs_on_pool("session.read"));
  EXPECT_FALSE(Daemon::runs_on_pool("system.status"));
  EXPECT_FALSE(Daemon::runs_on_pool("no.such.method"));
}

}  // namespace
}  // namespace psfcam::daemon
