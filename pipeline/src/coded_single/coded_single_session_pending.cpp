// The coded_single pipeline is not implemented yet: say so instead of returning a fake result.
#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline {

nlohmann::json run_coded_single_session(const RunContext&) {
  throw PipelineError("mode", "the coded_single pipeline is not available in this build yet");
}

}  // namespace psfcam::pipeline
