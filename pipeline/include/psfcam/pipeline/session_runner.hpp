#pragma once
// Run a capture mode's pipeline on a stored session (or any folder laid out like one):
// reads frames.tif + meta.json from `session_dir`, writes the mode's results and report.json there
// (or into `out_dir` when set). Used by the daemon after a capture (`pipeline.run`) and by
// `psfcam process`.

#include <atomic>
#include <filesystem>
#include <functional>
#include <memory>
#include <nlohmann/json.hpp>
#include <stdexcept>
#include <string>

#include "psfcam/pipeline/report.hpp"

namespace psfcam::pipeline {
namespace sweep {
class StreamingAllInFocus;
}

struct RunContext {
  std::filesystem::path session_dir;
  std::filesystem::path out_dir;                     // empty = session_dir
  nlohmann::json params = nlohmann::json::object();  // mode parameters (`--set k=v`)
  // progress(fraction 0..1, stage name); may be empty.
  std::function<void(double, const std::string&)> progress;
  // Set by the caller to ask the run to stop early; stages poll it between steps.
  const std::atomic<bool>* cancel = nullptr;
  // Sweep only: frames already pushed during the capture (the daemon's live path). When it holds
  // every frame of the session, the run takes the frames and the in-focus image from it instead of
  // reading frames.tif back. The frames are moved out (StreamingAllInFocus::take_frames), so a
  // stabilisation that warps them frees each one as it is replaced; the sums stay until the run
  // knows whether the frames were warped, and the coarse tier and the image are formed only if
  // they were not.
  std::shared_ptr<sweep::StreamingAllInFocus> streamed;
  // With `streamed`: the session's meta.json as the capture is writing it (the daemon syncs the
  // stack and writes the file beside the run), used instead of reading it. Null = read the file.
  nlohmann::json session_meta;
  // Sweep only: return the freed buffers kept by keep_freed_buffers() to the system once the stages
  // are done, before the files are written (the encoders' buffers then take their place rather than
  // adding to them: `psfcam process sweep`'s peak RSS 259 -> 248 MB at 1280x1024 x 20). Off in
  // psfcamd, where the release (about 30 ms on the development VM) would add to the wait after the
  // last frame and the job's end releases them anyway.
  bool release_freed_before_writing = false;
};

// Modes: "sweep", "coded_pair", "coded_single", "diffusion_pair". Returns the report (also written
// as report.json; its shared fields: report.hpp). Throws PipelineError for bad input and Cancelled,
// having written nothing, when ctx.cancel is set.
nlohmann::json run_session(const std::string& mode, const RunContext& ctx);

// One runner per mode (pipeline/src/<mode>/...); run_session dispatches to them.
nlohmann::json run_sweep_session(const RunContext& ctx);
nlohmann::json run_coded_pair_session(const RunContext& ctx);
nlohmann::json run_coded_single_session(const RunContext& ctx);
nlohmann::json run_diffusion_pair_session(const RunContext& ctx);

}  // namespace psfcam::pipeline
