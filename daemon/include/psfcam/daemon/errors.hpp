#pragma once
// Why a capture or a job was refused or failed, in the daemon's own terms. The capture code
// (sequencer, sync strategies, pattern files, job lanes, cost and settings checks) throws
// CaptureError; the daemon maps it to the wire's error (daemon.hpp: to_rpc_error) where it
// answers a request or records a job's failure, and nowhere else.

#include <nlohmann/json.hpp>
#include <stdexcept>
#include <string>

namespace psfcam::daemon {

class CaptureError : public std::runtime_error {
 public:
  enum class Kind {
    invalid_params,  // a request parameter or a rig profile entry is wrong (field names it)
    limit_exceeded,  // a configured limit would be broken (data.limit names it)
    not_found,       // no such job, pattern, ... (field names the parameter)
    busy,            // a capture is already running
    invalid_state,   // not allowed now (data.state), or the rig lacks what the mode needs
    device_error,    // a device failed or gave no frame (data.device, data.kind)
    io_error,        // the session could not be written (data.path)
    cancelled,       // the capture was aborted
  };

  // `field`: the offending parameter ("params.z_min_m", "rig.sync.strategy", "job"), empty when
  // none. `data`: what the error names besides the field (the limit and its value, the device, the
  // path, the job...), null when nothing.
  CaptureError(Kind kind, std::string field, const std::string& message, nlohmann::json data = nullptr)
      : std::runtime_error(message), kind_(kind), field_(std::move(field)), data_(std::move(data)) {}
  Kind kind() const { return kind_; }
  const std::string& field() const { return field_; }
  const nlohmann::json& data() const { return data_; }

 private:
  Kind kind_;
  std::string field_;
  nlohmann::json data_;
};

inline const char* to_string(CaptureError::Kind kind) {
  switch (kind) {
    case CaptureError::Kind::invalid_params:
      return "invalid_params";
    case CaptureError::Kind::limit_exceeded:
      return "limit_exceeded";
    case CaptureError::Kind::not_found:
      return "not_found";
    case CaptureError::Kind::busy:
      return "busy";
    case CaptureError::Kind::invalid_state:
      return "invalid_state";
    case CaptureError::Kind::device_error:
      return "device_error";
    case CaptureError::Kind::io_error:
      return "io_error";
    case CaptureError::Kind::cancelled:
      return "cancelled";
  }
  return "unknown";
}

}  // namespace psfcam::daemon
