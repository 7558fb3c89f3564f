#include "psfcam/pipeline/session_runner.hpp"

namespace psfcam::pipeline {

nlohmann::json run_session(const std::string& mode, const RunContext& ctx) {
  if (mode == "sweep") return run_sweep_session(ctx);
  if (mode == "coded_pair") return run_coded_pair_session(ctx);
  if (mode == "coded_single") return run_coded_single_session(ctx);
  if (mode == "diffusion_pair") return run_diffusion_pair_session(ctx);
  throw PipelineError(
      "mode", "unknown mode '" + mode + "' (expected sweep, coded_pair, coded_single or diffusion_pair)");
}

}  // namespace psfcam::pipeline
