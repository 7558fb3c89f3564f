// The daemon's capture errors on the wire: to_rpc_error gives each kind its code and puts the field
// in data.field, and a job's failure is recorded with the same code, message and data.
#include <gtest/gtest.h>

#include <chrono>
#include <stdexcept>
#include <utility>
#include <vector>

#include "psfcam/daemon/daemon.hpp"
#include "psfcam/daemon/errors.hpp"
#include "psfcam/daemon/jobs.hpp"
#include "psfcam/proto/protocol.hpp"

using namespace psfcam;
using daemon::CaptureError;
using nlohmann::json;
using Kind = CaptureError::Kind;

namespace {

const std::vector<std::pair<Kind, proto::ErrorCode>>& every_kind() {
  static const std::vector<std::pair<Kind, proto::ErrorCode>> kinds = {
      {Kind::invalid_params, proto::ErrorCode::invalid_params},
      {Kind::limit_exceeded, proto::ErrorCode::limit_exceeded},
      {Kind::not_found, proto::ErrorCode::not_found},
      {Kind::busy, proto::ErrorCode::busy},
      {Kind::invalid_state, proto::ErrorCode::invalid_state},
      {Kind::device_error, proto::ErrorCode::device_error},
      {Kind::io_error, proto::ErrorCode::io_error},
      {Kind::cancelled, proto::ErrorCode::cancelled},
  };
  return kinds;
}

}  // namespace

TEST(CaptureError, EveryKindMapsToTheCodeOfItsNameWithTheFieldInData) {
  for (const auto& [kind, code] : every_kind()) {
    const proto::RpcError r =
        daemon::to_rpc_error(CaptureError(kind, "params.z_min_m", "params.z_min_m: too near"));
    EXPECT_EQ(r.code(), code) << daemon::to_string(kind);
    EXPECT_EQ(proto::to_string(r.code()), daemon::to_string(kind));
    EXPECT_STREQ(r.what(), "params.z_min_m: too near");
    const json want = {{"field", "params.z_min_m"}};
    EXPECT_EQ(r.data(), want) << r.data().dump();
  }
}

TEST(CaptureError, TheDataKeepsWhatTheErrorNamesBesidesTheField) {
  const proto::RpcError r = daemon::to_rpc_error(CaptureError(
      Kind::limit_exceeded, "params.pattern", "too big", {{"limit", "max_pattern_pixels"}, {"value", 7}}));
  const json both = {{"field", "params.pattern"}, {"limit", "max_pattern_pixels"}, {"value", 7}};
  EXPECT_EQ(r.data(), both);
  // No field: no data.field.
  const proto::RpcError d = daemon::to_rpc_error(
      CaptureError(Kind::device_error, "", "camera: no frame", {{"device", "camera"}, {"kind", "timeout"}}));
  const json device = {{"device", "camera"}, {"kind", "timeout"}};
  EXPECT_EQ(d.data(), device);
  EXPECT_FALSE(d.data().contains("field"));
  // Nothing named: null data, which a reply sends as {} with the code's name.
  const proto::RpcError n = daemon::to_rpc_error(CaptureError(Kind::cancelled, "", "capture aborted"));
  EXPECT_TRUE(n.data().is_null());
  const json reply = json::parse(proto::make_error(1, n.code(), n.what(), n.data()));
  const json named = {{"name", "cancelled"}};
  EXPECT_EQ(reply["error"]["data"], named);
}

TEST(CaptureError, AJobsFailureIsRecordedWithTheWireCodeMessageAndData) {
  const daemon::JobFailure bad = daemon::job_failure(CaptureError(Kind::not_found, "job", "no job 'job-9'"));
  EXPECT_FALSE(bad.cancelled);
  const json not_found = {{"code", static_cast<int>(proto::ErrorCode::not_found)},
                          {"message", "no job 'job-9'"},
                          {"data", {{"field", "job"}}}};
  EXPECT_EQ(bad.error, not_found);
  const daemon::JobFailure cancelled =
      daemon::job_failure(CaptureError(Kind::cancelled, "", "capture aborted"));
  EXPECT_TRUE(cancelled.cancelled);
  EXPECT_EQ(cancelled.error["code"], static_cast<int>(proto::ErrorCode::cancelled));
  EXPECT_TRUE(cancelled.error["data"].is_null());
  // The daemon's own RpcErrors (pipeline runs) as they are; anything else is an internal error.
  const daemon::JobFailure rpc = daemon::job_failure(
      proto::RpcError(proto::ErrorCode::pipeline_error, "bad stack", {{"field", "session"}}));
  EXPECT_EQ(rpc.error["code"], static_cast<int>(proto::ErrorCode::pipeline_error));
  const json session = {{"field", "session"}};
  EXPECT_EQ(rpc.error["data"], session);
  const daemon::JobFailure other = daemon::job_failure(std::runtime_error("oops"));
  const json internal = {{"code", static_cast<int>(proto::ErrorCode::internal_error)},
                         {"message", "oops"},
                         {"data", json::object()}};
  EXPECT_EQ(other.error, internal);
}

TEST(CaptureError, AJobThatThrowsOneEndsFailedOrCancelledWithItsRecord) {
  daemon::Jobs jobs(4, daemon::job_failure);
  auto failed = jobs.submit("pipeline", "compute", [](daemon::Job&) -> json {
    throw CaptureError(Kind::invalid_params, "params.params", "params.params: no");
  });
  auto cancelled = jobs.submit("capture", "capture", [](daemon::Job&) -> json {
    throw CaptureError(Kind::cancelled, "", "capture aborted");
  });
  const json f = jobs.wait_for_session(*failed, std::chrono::seconds(30));
  const json c = jobs.wait_for_session(*cancelled, std::chrono::seconds(30));
  EXPECT_EQ(f["state"], "failed") << f.dump();
  const json invalid = {{"code", static_cast<int>(proto::ErrorCode::invalid_params)},
                        {"message", "params.params: no"},
                        {"data", {{"field", "params.params"}}}};
  EXPECT_EQ(f["error"], invalid);
  EXPECT_EQ(c["state"], "cancelled") << c.dump();
  EXPECT_EQ(c["error"]["code"], static_cast<int>(proto::ErrorCode::cancelled));
  jobs.stop();
}
