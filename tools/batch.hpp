#pragma once
// `psfcam batch`: reprocess many stored sessions, one task per session, as a SLURM job array or on
// this machine. Each task runs `psfcam process <mode>` on its session and writes the results, the
// task's log and provenance.json into SESSION/reprocessed/LABEL/. A task whose result is current
// (same parameters, same psfcam version, inputs unchanged) is skipped; failed and lost tasks are run
// again by the next submit.

#include <filesystem>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace psfcam::tools::batch {

namespace fs = std::filesystem;

struct Request {
  nlohmann::json overrides = nlohmann::json::object();  // --set k=v, recorded in provenance
  std::string label;                                    // result folder name
  std::vector<fs::path> sessions;                       // absolute
  fs::path work_dir;                                    // manifests, job script, scheduler logs
};

// An error in the request: `field` names the option ("--set", "SESSION").
class BatchError : public std::runtime_error {
 public:
  BatchError(std::string field, const std::string& message)
      : std::runtime_error(field + ": " + message), field_(std::move(field)) {}
  const std::string& field() const { return field_; }

 private:
  std::string field_;
};

// "default" without overrides, else "set-" and 8 hex digits of the overrides' canonical JSON.
std::string default_label(const nlohmann::json& overrides);
// SESSION/reprocessed/LABEL.
fs::path result_dir(const fs::path& session, const std::string& label);
// Checks that `session` is a session folder (meta.json with a known mode); returns its mode.
std::string session_mode(const fs::path& session);

// A task as status and collect see it: state is one of missing, queued, running, ok, failed, stale
// (an ok result made with other inputs, parameters or psfcam version) or lost (queued or running,
// but its scheduler no longer has it).
struct TaskStatus {
  fs::path session;
  std::string state;
  nlohmann::json provenance;  // null when missing
  std::string detail;         // the reason for failed, stale and lost
};
TaskStatus task_status(const Request& req, const fs::path& session);
bool needs_run(const TaskStatus& s);

// Writes WORK_DIR/LABEL-<time>.manifest.json listing the sessions to run, marks each queued.
fs::path write_manifest(const Request& req, const std::vector<fs::path>& sessions,
                        const nlohmann::json& scheduler);
// Runs task `index` of a manifest: `psfcam process <mode>` with the overrides; writes provenance.
// Returns 0 when the task succeeded.
int run_task(const fs::path& manifest, std::size_t index);
// Runs every task of a manifest on this machine, `parallel` at a time; returns the failures.
int run_local(const fs::path& manifest, int parallel);
// Submits the manifest as one `sbatch --array` job; returns the job id.
std::string submit_slurm(const fs::path& manifest, const std::vector<std::string>& sbatch_args);

}  // namespace psfcam::tools::batch
