// run_sweep_session: load a stack, run the sweep pipeline, write the results and report.json.
#include <exception>
#include <functional>
#include <future>
#include <opencv2/imgproc.hpp>
#include <vector>

#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/allocator.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/stack_io.hpp"
#include "psfcam/pipeline/sweep/stage_report.hpp"
#include "psfcam/pipeline/sweep/streaming.hpp"
#include "psfcam/pipeline/sweep/sweep_pipeline.hpp"

namespace psfcam::pipeline {
namespace fs = std::filesystem;

namespace {

void write_outputs(const fs::path& out, const sweep::SweepResult& r, int frame_count, nlohmann::json& files) {
  // Each file on a thread of its own: they are independent, and most of a file's time is the wait
  // for the disk to confirm it (every file is synced before it takes its name). About 100 ms one
  // after the other for the sweep's eight files at 1280×1024.
  std::vector<std::function<void()>> writes = {
      [&] {
        imageio::write_tiff(out / "allfocus.tif", r.all_in_focus,
                            "psfcam sweep all-in-focus, float32 grey 0..1");
      },
      [&] {
        imageio::write_tiff(out / "index.tif", r.index,
                            "psfcam sweep in-focus index, float32 0-based, NaN unknown");
      },
      [&] {
        imageio::write_tiff(out / "confidence.tif", r.confidence, "psfcam sweep confidence, float32 0..1");
      },
      [&] { imageio::write_png_preview(out / "allfocus.png", r.all_in_focus, 0.0, 1.0); },
      [&] {
        imageio::write_png_preview(out / "index.png", r.index, 0.0, frame_count - 1.0, cv::COLORMAP_VIRIDIS);
      },
      [&] { imageio::write_png_preview(out / "confidence.png", r.confidence, 0.0, 1.0); },
  };
  if (!r.depth.empty()) {
    writes.emplace_back([&] {
      imageio::write_tiff(out / "depth.tif", r.depth, "psfcam sweep depth, float32 metres, inf = infinity");
    });
    writes.emplace_back([&] {
      // Preview in dioptres: finite everywhere (infinity → 0) and even across the sweep's steps.
      cv::Mat dioptres;
      cv::divide(1.0, r.depth, dioptres);
      imageio::write_png_preview(out / "depth.png", dioptres, 0.0, 0.0, cv::COLORMAP_VIRIDIS);
    });
  }
  std::vector<std::future<void>> pending;
  pending.reserve(writes.size());
  for (const auto& w : writes) pending.push_back(std::async(std::launch::async, w));
  // Every write finishes before the first failure (in the order above) is reported.
  std::exception_ptr failure;
  for (auto& p : pending) {
    try {
      p.get();
    } catch (...) {
      if (!failure) failure = std::current_exception();
    }
  }
  try {
    if (failure) std::rethrow_exception(failure);
  } catch (const imageio::ImageIoError& e) {
    throw PipelineError(e.path().string(), e.what());
  }
  files["allfocus"] = {{"file", "allfocus.tif"}, {"type", "float32 grey, 0..1 of the sensor range"}};
  files["index"] = {{"file", "index.tif"}, {"type", "float32 0-based frame index, NaN unknown"}};
  files["confidence"] = {{"file", "confidence.tif"}, {"type", "float32 0..1"}};
  files["previews"] = {"allfocus.png", "index.png", "confidence.png"};
  if (!r.depth.empty()) {
    files["depth"] = {{"file", "depth.tif"}, {"type", "float32 metres, +inf at infinity focus, NaN unknown"}};
    files["previews"].push_back("depth.png");
  }
}

// The session's meta for frames streamed during its capture: the copy the capture handed over
// while it writes meta.json, or the file.
FocalStack streamed_session_meta(const RunContext& ctx, int frame_count) {
  if (ctx.session_meta.is_null()) return load_session_meta(ctx.session_dir, frame_count);
  return session_meta_from(ctx.session_meta, ctx.session_dir / "meta.json", frame_count);
}

// What the run takes from the frames pushed during the capture: the in-focus sums, formed into the
// image only once stabilisation has left the frames as they were pushed (with a warp, a hand-held
// capture, both would be thrown away), and the stabiliser's per-frame half.
sweep::StreamedAllInFocus streamed_from(sweep::StreamingAllInFocus* live) {
  sweep::StreamedAllInFocus streamed;
  streamed.params = live->params();
  streamed.frames = live->frame_count();
  streamed.form = [live](sweep::StreamedAllInFocus& s, const std::vector<cv::Mat>& unwarped) {
    live->finish(unwarped);
    s.finished = live->finished();
    s.image = live->all_in_focus(&s.coarse_fraction, &s.evidence);
    s.noise_sigma = live->noise_sigma();
    live->release_sums();
  };
  streamed.discard = [live] { live->release_sums(); };
  streamed.tracking = [live] { return live->take_tracking(); };
  return streamed;
}

}  // namespace

nlohmann::json run_sweep_session(const RunContext& ctx) {
  sweep::StageTimer timer;
  const sweep::SweepParams params = sweep::parse_sweep_params(ctx.params);
  if (ctx.progress) ctx.progress(0.0, "load");
  // Frames pushed during the capture are used when they are the session's frames in its order
  // (every schedule slot filled, frame i = slot i); anything else reads frames.tif back.
  sweep::StreamingAllInFocus* live = ctx.streamed.get();
  bool use_live = live && live->complete() && fs::is_directory(ctx.session_dir);
  FocalStack stack;
  if (use_live) {
    stack = streamed_session_meta(ctx, live->frame_count());
    const nlohmann::json mf = stack.meta.value("frames", nlohmann::json::array());
    use_live = mf.is_array() && static_cast<int>(mf.size()) == live->frame_count();
    for (int i = 0; use_live && i < live->frame_count(); ++i) {
      const auto& f = mf[static_cast<std::size_t>(i)];
      use_live = f.is_object() && f.value("slot", -1) == i;
    }
  }
  // Offline, frames are converted to grey floats as each page is read (load_stack_unit_grey); the
  // batch in-focus stage sums them as the live path does (StripedFocusWeights), so an offline run
  // of a session writes the live run's files.
  if (!use_live) stack = load_stack_unit_grey(ctx.session_dir);
  const std::string source =
      use_live ? std::string("frames streamed during the capture") : stack.source.string();
  fs::path out = ctx.out_dir;
  if (out.empty()) out = fs::is_directory(ctx.session_dir) ? ctx.session_dir : ctx.session_dir.parent_path();
  std::error_code ec;
  fs::create_directories(out, ec);
  if (!fs::is_directory(out)) throw PipelineError("out_dir", "cannot create output folder " + out.string());

  const bool colour = !use_live && stack.colour;  // the live path takes grey frames only
  std::vector<cv::Mat> frames;
  sweep::StreamedAllInFocus streamed;
  if (use_live) {
    streamed = streamed_from(live);
    // The only reference: a warp frees each frame it replaces.
    frames = live->take_frames(/*keep_sums=*/true);
  } else {
    frames = std::move(stack.frames);
  }
  const int frame_count = static_cast<int>(frames.size());
  const double load_ms = timer.elapsed_ms();

  auto progress = [&](double f, const std::string& stage) {
    if (ctx.progress) ctx.progress(0.05 + 0.9 * f, stage);
  };
  sweep::SweepResult result = sweep::run_sweep(std::move(frames), stack.focus_distance_m, params, progress,
                                               ctx.cancel, use_live ? &streamed : nullptr);

  nlohmann::json report = result.report;
  report["input"] = {{"source", source},
                     {"meta", stack.meta_path.string()},
                     {"bit_depth", stack.bit_depth},
                     {"colour", colour},
                     {"load_ms", load_ms}};
  if (colour) report["input"]["note"] = "colour frames were processed as grey (luma)";
  // The stack and the stages' planes are freed by now (RunContext::release_freed_before_writing).
  if (ctx.release_freed_before_writing) release_freed_buffers();
  nlohmann::json files = nlohmann::json::object();
  write_outputs(out, result, frame_count, files);
  report["outputs"] = files;
  report["total_ms"] = timer.elapsed_ms();
  try {
    imageio::atomic_write(out / "report.json", report.dump(2) + "\n");
  } catch (const imageio::ImageIoError& e) {
    throw PipelineError(e.path().string(), e.what());
  }
  if (ctx.progress) ctx.progress(1.0, "done");
  return report;
}

}  // namespace psfcam::pipeline
