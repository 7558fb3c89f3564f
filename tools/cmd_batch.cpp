// `psfcam batch [--set k=v ...] [--local N] SESSION...`: reprocess stored sessions as one SLURM job
// array (`sbatch --array`), or on this machine with --local N; `batch status` and `batch collect`
// print a table of the tasks and their results (batch.hpp).
#include <unistd.h>

#include <fstream>
#include <iomanip>
#include <iostream>
#include <memory>
#include <nlohmann/json.hpp>

#include "batch.hpp"
#include "cli_util.hpp"
#include "commands.hpp"

namespace psfcam::tools {
namespace {

using nlohmann::json;
namespace fs = std::filesystem;

struct BatchArgs {
  std::string preset;
  std::vector<std::string> sets;
  std::string name;
  std::vector<std::string> sessions;
  std::string work_dir = "psfcam-batch";
  int local = 0;
  std::vector<std::string> sbatch_args;
  std::string manifest;
  std::size_t index = 0;
};

// The parameters, label and session list every batch subcommand shares.
void add_selection(CLI::App* cmd, BatchArgs& a) {
  add_preset_option(cmd, a.preset);
  cmd->add_option("--set", a.sets,
                  "pipeline parameter k=v (repeatable), as for `psfcam process`; recorded in provenance")
      ->expected(1)
      ->allow_extra_args(false)
      ->multi_option_policy(CLI::MultiOptionPolicy::TakeAll);
  cmd->add_option("--name", a.name, "result folder SESSION/reprocessed/NAME (default: from the parameters)");
  cmd->add_option("sessions", a.sessions, "session folders")->check(CLI::ExistingDirectory);
}

batch::Request make_request(const BatchArgs& a) {
  batch::Request req;
  try {
    req.overrides = with_preset(parse_set(a.sets), a.preset);
  } catch (const std::invalid_argument& e) {
    throw batch::BatchError("--set", e.what());
  }
  if (a.sessions.empty()) throw batch::BatchError("SESSION", "give at least one session folder");
  req.label = a.name.empty() ? batch::default_label(req.overrides) : a.name;
  if (req.label.find('/') != std::string::npos || req.label == "." || req.label == "..")
    throw batch::BatchError("--name", "'" + req.label + "' must be a plain folder name");
  for (const auto& s : a.sessions) {
    const fs::path p = fs::absolute(s).lexically_normal();
    batch::session_mode(p);
    req.sessions.push_back(p);
  }
  req.work_dir = fs::absolute(a.work_dir);
  return req;
}

std::string value_or_dash(const json& j, const char* key) {
  if (!j.is_object() || !j.contains(key) || j[key].is_null()) return "-";
  return j[key].is_string() ? j[key].get<std::string>() : j[key].dump();
}

// Left-aligned columns; the last cell is not padded.
void print_row(const std::vector<std::string>& cells, const std::vector<int>& widths) {
  for (std::size_t i = 0; i + 1 < cells.size(); ++i)
    std::cout << std::left << std::setw(widths.at(i)) << cells[i] << "  ";
  std::cout << cells.back() << "\n";
}

int status(const BatchArgs& a, const GlobalOptions& opts, bool collect) {
  const batch::Request req = make_request(a);
  json rows = json::array();
  int not_ok = 0;
  if (!opts.json)
    print_row(collect ? std::vector<std::string>{"SESSION", "STATE", "FRAMES", "METHOD", "SECONDS", "DEPTH",
                                                 "RESULT"}
                      : std::vector<std::string>{"SESSION", "STATE", "FINISHED", "HOST", "DETAIL"},
              collect ? std::vector<int>{28, 8, 6, 8, 8, 6} : std::vector<int>{28, 8, 20, 14});
  for (const auto& session : req.sessions) {
    const batch::TaskStatus s = batch::task_status(req, session);
    if (s.state != "ok") ++not_ok;
    const fs::path dir = batch::result_dir(session, req.label);
    const json report =
        collect && s.state == "ok" ? json::parse(std::ifstream(dir / "report.json"), nullptr, false) : json();
    json row{{"session", session.string()},
             {"state", s.state},
             {"detail", s.detail},
             {"result", dir.string()},
             {"provenance", s.provenance}};
    if (collect) row["report"] = report.is_discarded() ? json() : report;
    rows.push_back(row);
    if (opts.json) continue;
    const std::string name = session.filename().string();
    if (collect) {
      const json r = row["report"];
      const std::string seconds = r.is_object() && r.contains("total_ms")
                                      ? std::to_string(r["total_ms"].get<double>() / 1000.0).substr(0, 5)
                                      : "-";
      const std::string depth =
          r.is_object() && r.contains("depth") ? value_or_dash(r["depth"], "available") : "-";
      print_row({name, s.state, value_or_dash(r, "frames"), value_or_dash(r, "method"), seconds, depth,
                 s.state == "ok" ? dir.string() : s.detail},
                {28, 8, 6, 8, 8, 6});
    } else {
      print_row({name, s.state, value_or_dash(s.provenance, "finished"), value_or_dash(s.provenance, "host"),
                 s.detail},
                {28, 8, 20, 14});
    }
  }
  if (opts.json) std::cout << json{{"label", req.label}, {"tasks", rows}}.dump(2) << "\n";
  return collect && not_ok > 0 ? kExitFailure : kExitOk;
}

int submit(const BatchArgs& a, const GlobalOptions& opts) {
  const batch::Request req = make_request(a);
  std::vector<fs::path> todo;
  std::size_t current = 0, in_flight = 0;
  for (const auto& session : req.sessions) {
    const batch::TaskStatus s = batch::task_status(req, session);
    if (!batch::needs_run(s)) {
      (s.state == "ok" ? current : in_flight)++;
      continue;
    }
    if (s.state == "failed" || s.state == "lost" || s.state == "stale")
      std::cout << "retrying " << session.string() << " (" << s.state << ": " << s.detail << ")\n";
    todo.push_back(session);
  }
  std::cout << req.sessions.size() << " session(s), label " << req.label << ": " << current << " current, "
            << in_flight << " queued or running, " << todo.size() << " to run\n";
  if (todo.empty()) return kExitOk;
  if (a.local > 0) {
    const fs::path manifest = batch::write_manifest(
        req, todo, {{"kind", "local"}, {"host", ""}, {"pid", static_cast<int>(getpid())}});
    const int failures = batch::run_local(manifest, a.local);
    std::cout << todo.size() - static_cast<std::size_t>(failures) << " ok, " << failures << " failed"
              << (failures ? " (psfcam batch status lists their logs)" : "") << "\n";
    return failures ? kExitFailure : kExitOk;
  }
  const fs::path manifest = batch::write_manifest(req, todo, {{"kind", "slurm"}});
  try {
    const std::string job = batch::submit_slurm(manifest, a.sbatch_args);
    std::cout << "submitted job array " << job << " (" << todo.size() << " task(s)); manifest "
              << manifest.string() << "\n";
    if (opts.json)
      std::cout << json{{"job", job}, {"tasks", todo.size()}, {"manifest", manifest.string()}}.dump() << "\n";
  } catch (const std::exception& e) {
    std::cerr << "psfcam batch: " << e.what() << " (without SLURM, use --local N)\n";
    return kExitFailure;
  }
  return kExitOk;
}

// Runs `body`, mapping a bad request to a usage error naming the option.
template <typename F>
void guarded(const char* what, int& exit_code, F&& body) {
  try {
    exit_code = body();
  } catch (const batch::BatchError& e) {
    std::cerr << "psfcam " << what << ": " << e.what() << "\n";
    exit_code = kExitUsage;
  } catch (const std::exception& e) {
    std::cerr << "psfcam " << what << ": " << e.what() << "\n";
    exit_code = kExitFailure;
  }
}

const CommandRegistrar kBatch("batch", [](CLI::App& app, const GlobalOptions& opts, int& exit_code) {
  auto a = std::make_shared<BatchArgs>();
  auto s = std::make_shared<BatchArgs>();
  auto t = std::make_shared<BatchArgs>();
  CLI::App* cmd =
      app.add_subcommand("batch", "reprocess sessions: one SLURM job array (sbatch --array), or --local N");
  add_selection(cmd, *a);
  cmd->add_option("--local", a->local, "run the tasks on this machine, N at a time, without a scheduler")
      ->check(CLI::PositiveNumber);
  cmd->add_option("--work-dir", a->work_dir,
                  "where manifests, the job script and SLURM's logs go (shared with the nodes)")
      ->capture_default_str();
  cmd->add_option("--sbatch-arg", a->sbatch_args,
                  "extra sbatch option, e.g. --sbatch-arg=--partition=gpu (repeatable)")
      ->expected(1)
      ->allow_extra_args(false)
      ->multi_option_policy(CLI::MultiOptionPolicy::TakeAll);
  cmd->require_subcommand(0, 1);
  CLI::App* st =
      cmd->add_subcommand("status", "table of the tasks: state, when, where, the log of a failure");
  add_selection(st, *s);
  CLI::App* co = cmd->add_subcommand("collect", "table of the results (exit 1 while any task is not ok)");
  add_selection(co, *s);
  CLI::App* task = cmd->add_subcommand("task", "run one task of a manifest (what each array task runs)");
  task->add_option("--manifest", t->manifest, "manifest written by psfcam batch")->required();
  task->add_option("--index", t->index, "task index ($SLURM_ARRAY_TASK_ID)")->required();
  st->callback([s, &opts, &exit_code] {
    guarded("batch status", exit_code, [&] { return status(*s, opts, false); });
  });
  co->callback([s, &opts, &exit_code] {
    guarded("batch collect", exit_code, [&] { return status(*s, opts, true); });
  });
  task->callback([t, &exit_code] {
    guarded("batch task", exit_code,
            [&] { return batch::run_task(t->manifest, t->index) ? kExitFailure : kExitOk; });
  });
  cmd->callback([a, cmd, &opts, &exit_code] {
    if (cmd->get_subcommands().empty()) guarded("batch", exit_code, [&] { return submit(*a, opts); });
  });
});

}  // namespace
}  // namespace psfcam::tools
