#pragma once
// What every mode's report.json shares, and the one error and cancel rule of every pipeline.
//
// report.json (all modes):
//   {"schema": "psfcam.report/1", "mode": "sweep"|"coded_pair"|"coded_single"|"diffusion_pair",
//    "status": "complete", "total_ms": <wall time>, "stages": [{"name", "ms", "metrics", "model"}],
//    "model_order": [{"decision", "chosen", "criterion", "measured"}], ...the mode's own fields}
// A stage's `metrics` are the figures it measured, its `model` the choices it made (and why).
// `model_order` gathers, in one list, every choice of how much model the run used that was made
// from the data (a motion model, a pass run or skipped, a number of hypotheses), each with the
// criterion it was decided by and the value measured against it.
//
// Errors: every bad parameter or input is a PipelineError whose field names it ("params.window_px",
// "frames.tif"). Cancel: a run whose cancel flag is set throws Cancelled (field "cancel") from its
// next check and writes nothing: no partial result files, no report.json.

#include <atomic>
#include <chrono>
#include <nlohmann/json.hpp>
#include <stdexcept>
#include <string>

namespace psfcam::pipeline {

inline constexpr const char* kReportSchema = "psfcam.report/1";

// A bad parameter or input: `field` names it (e.g. "params.d", "frames.tif").
class PipelineError : public std::runtime_error {
 public:
  PipelineError(std::string field, const std::string& message)
      : std::runtime_error(message), field_(std::move(field)) {}
  const std::string& field() const { return field_; }

 private:
  std::string field_;
};

// The run was asked to stop; nothing was written.
class Cancelled : public PipelineError {
 public:
  explicit Cancelled(const std::string& what) : PipelineError("cancel", what + " was cancelled") {}
};

// Throws Cancelled("<what>") when `cancel` is set.
inline void throw_if_cancelled(const std::atomic<bool>* cancel, const std::string& what) {
  if (cancel != nullptr && cancel->load()) throw Cancelled(what);
}

// One stage's entry in report.json's `stages`.
struct StageReport {
  std::string name;
  double ms = 0.0;
  nlohmann::json metrics = nlohmann::json::object();
  nlohmann::json model = nlohmann::json::object();

  nlohmann::json to_json() const {
    return {{"name", name}, {"ms", ms}, {"metrics", metrics}, {"model", model}};
  }
};

// One entry of report.json's `model_order`.
inline nlohmann::json model_decision(const std::string& decision, nlohmann::json chosen,
                                     const std::string& criterion, nlohmann::json measured) {
  return {{"decision", decision},
          {"chosen", std::move(chosen)},
          {"criterion", criterion},
          {"measured", std::move(measured)}};
}

// Wall-clock time since construction (or the last restart), in milliseconds.
class StageTimer {
 public:
  StageTimer() : start_(std::chrono::steady_clock::now()) {}
  double elapsed_ms() const {
    return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start_).count();
  }
  void restart() { start_ = std::chrono::steady_clock::now(); }

 private:
  std::chrono::steady_clock::time_point start_;
};

// Sets the fields every report shares (schema, mode, status, stages, total_ms) on `report`, which
// keeps its mode-specific fields.
// `stages` is the array of StageReport::to_json() in run order.
inline void finish_report(nlohmann::json& report, const std::string& mode, nlohmann::json stages,
                          double total_ms) {
  report["schema"] = kReportSchema;
  report["mode"] = mode;
  report["status"] = "complete";
  report["stages"] = std::move(stages);
  report["total_ms"] = total_ms;
}

}  // namespace psfcam::pipeline
