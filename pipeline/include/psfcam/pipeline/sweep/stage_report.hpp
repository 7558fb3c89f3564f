#pragma once
// What every sweep stage returns beside its result: how long it took, the figures it measured and
// the model choices it made (written into report.json).

#include <nlohmann/json.hpp>

#include <chrono>
#include <string>

namespace psfcam::pipeline::sweep {

struct StageReport {
  std::string stage;
  double time_ms = 0.0;
  nlohmann::json metrics = nlohmann::json::object();
  nlohmann::json model = nlohmann::json::object();

  nlohmann::json to_json() const {
    return {{"stage", stage}, {"time_ms", time_ms}, {"metrics", metrics}, {"model", model}};
  }
};

// Wall-clock time since construction, in milliseconds.
class StageTimer {
 public:
  StageTimer() : start_(std::chrono::steady_clock::now()) {}
  double elapsed_ms() const {
    return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start_).count();
  }

 private:
  std::chrono::steady_clock::time_point start_;
};

}  // namespace psfcam::pipeline::sweep
