#include "batch.hpp"

#include <fcntl.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <ctime>
#include <fstream>
#include <iostream>
#include <mutex>
#include <sstream>
#include <thread>

#include "psfcam/imageio/imageio.hpp"

extern char** environ;

namespace psfcam::tools::batch {
namespace {

using nlohmann::json;

std::string utc_now() {
  const std::time_t t = std::time(nullptr);
  std::tm tm{};
  gmtime_r(&t, &tm);
  char buf[32];
  std::strftime(buf, sizeof buf, "%Y-%m-%dT%H:%M:%SZ", &tm);
  return buf;
}

std::string host_name() {
  char buf[256] = {};
  if (gethostname(buf, sizeof buf - 1) != 0) return "unknown";
  return buf;
}

json read_json(const fs::path& p) {
  std::ifstream in(p);
  if (!in) return nullptr;
  json j = json::parse(in, nullptr, false);
  return j.is_discarded() ? json() : j;
}

void write_json(const fs::path& p, const json& j) { imageio::atomic_write(p, j.dump(2) + "\n"); }

// The inputs a result was computed from: meta.json and frames.tif, by size and modification time.
json fingerprint(const fs::path& session) {
  json out = json::object();
  for (const char* name : {"meta.json", "frames.tif"}) {
    std::error_code ec;
    const auto size = fs::file_size(session / name, ec);
    if (ec) continue;
    const auto mtime = fs::last_write_time(session / name, ec).time_since_epoch();
    out[name] = {{"bytes", size},
                 {"mtime_ns", std::chrono::duration_cast<std::chrono::nanoseconds>(mtime).count()}};
  }
  return out;
}

// The `psfcam process` subcommand of a capture mode.
std::string process_command(const std::string& mode) {
  if (mode == "sweep") return "sweep";
  if (mode == "coded_pair") return "coded-pair";
  if (mode == "coded_single") return "coded-single";
  if (mode == "diffusion_pair") return "diffusion-pair";
  return "";
}

// {"a":{"b":1},"m":"zhou"} → ["a.b=1", "m=zhou"]: the overrides as `--set` arguments again.
void flatten(const json& j, const std::string& prefix, std::vector<std::string>& out) {
  for (const auto& [k, v] : j.items()) {
    const std::string key = prefix.empty() ? k : prefix + "." + k;
    if (v.is_object())
      flatten(v, key, out);
    else
      out.push_back(key + "=" + (v.is_string() ? v.get<std::string>() : v.dump()));
  }
}

// Runs argv with stdout and stderr to `log` (or captured into `output` when log is empty); waits.
int run_process(const std::vector<std::string>& argv, const fs::path& log, std::string* output = nullptr) {
  std::vector<char*> args;
  for (const auto& a : argv) args.push_back(const_cast<char*>(a.c_str()));
  args.push_back(nullptr);
  int pipe_fd[2] = {-1, -1};
  posix_spawn_file_actions_t fa;
  posix_spawn_file_actions_init(&fa);
  posix_spawn_file_actions_addopen(&fa, 0, "/dev/null", O_RDONLY, 0);
  if (!log.empty()) {
    posix_spawn_file_actions_addopen(&fa, 1, log.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0640);
  } else {
    if (pipe(pipe_fd) != 0) throw std::runtime_error("pipe: " + std::string(std::strerror(errno)));
    posix_spawn_file_actions_adddup2(&fa, pipe_fd[1], 1);
    posix_spawn_file_actions_addclose(&fa, pipe_fd[0]);
  }
  posix_spawn_file_actions_adddup2(&fa, 1, 2);
  pid_t pid = -1;
  const int rc = posix_spawnp(&pid, args[0], &fa, nullptr, args.data(), environ);
  posix_spawn_file_actions_destroy(&fa);
  if (pipe_fd[1] >= 0) close(pipe_fd[1]);
  if (rc != 0) {
    if (pipe_fd[0] >= 0) close(pipe_fd[0]);
    throw std::runtime_error(argv[0] + ": " + std::strerror(rc));
  }
  if (pipe_fd[0] >= 0) {
    char buf[4096];
    ssize_t n;
    while ((n = read(pipe_fd[0], buf, sizeof buf)) > 0)
      if (output) output->append(buf, static_cast<std::size_t>(n));
    close(pipe_fd[0]);
  }
  int status = 0;
  while (waitpid(pid, &status, 0) < 0 && errno == EINTR) {
  }
  return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
}

fs::path own_executable() {
  std::error_code ec;
  const fs::path p = fs::read_symlink("/proc/self/exe", ec);
  return ec ? fs::path("psfcam") : p;
}

// Whether the scheduler that took a queued or running task still has it.
bool still_scheduled(const json& prov) {
  const json& s = prov.value("scheduler", json::object());
  if (s.value("kind", "") == "local") {
    const int pid = prov.value("pid", s.value("pid", 0));
    if (prov.value("host", s.value("host", "")) != host_name()) return true;  // cannot tell from here
    return pid > 0 && (kill(pid, 0) == 0 || errno == EPERM);
  }
  const json job = read_json(fs::path(prov.value("manifest", "")).concat(".job"));
  if (!job.is_object()) return false;  // sbatch never answered
  std::string out;
  const std::string task = job.value("job", "") + "_" + std::to_string(prov.value("index", 0));
  try {
    // squeue forgets a finished job after MinJobAge and then calls its id invalid.
    if (run_process({"squeue", "-h", "-j", task, "-o", "%T"}, {}, &out) != 0)
      return out.find("Invalid job id") == std::string::npos;
  } catch (const std::exception&) {
    return true;  // no squeue here: cannot tell
  }
  return out.find_first_not_of(" \n") != std::string::npos;
}

}  // namespace

std::string default_label(const nlohmann::json& overrides) {
  if (overrides.empty()) return "default";
  // A preset alone names its folder.
  if (overrides.size() == 1 && overrides.contains("preset") && overrides["preset"].is_string())
    return overrides["preset"].get<std::string>();
  std::uint32_t h = 2166136261u;  // FNV-1a of the canonical (sorted-key) JSON
  for (const unsigned char c : overrides.dump()) h = (h ^ c) * 16777619u;
  char buf[16];
  std::snprintf(buf, sizeof buf, "%08x", h);
  return std::string("set-") + buf;
}

fs::path result_dir(const fs::path& session, const std::string& label) {
  return session / "reprocessed" / label;
}

std::string session_mode(const fs::path& session) {
  const json meta = read_json(session / "meta.json");
  if (!meta.is_object())
    throw BatchError("SESSION", session.string() + " is not a session folder (no readable meta.json)");
  const std::string mode = meta.value("mode", "");
  if (process_command(mode).empty())
    throw BatchError("SESSION", session.string() + "/meta.json: mode '" + mode +
                                    "' is not one of sweep, coded_pair, coded_single, diffusion_pair");
  return mode;
}

TaskStatus task_status(const Request& req, const fs::path& session) {
  TaskStatus s{session, "missing", read_json(result_dir(session, req.label) / "provenance.json"), ""};
  if (!s.provenance.is_object()) {
    s.provenance = nullptr;
    return s;
  }
  s.state = s.provenance.value("state", "missing");
  if (s.state == "queued" || s.state == "running") {
    if (!still_scheduled(s.provenance)) {
      s.state = "lost";
      s.detail = "its scheduler no longer has it";
    }
  } else if (s.state == "failed") {
    s.detail = "exit " + std::to_string(s.provenance.value("exit_code", -1)) + ", log " +
               s.provenance.value("log", std::string());
  } else if (s.state == "ok") {
    if (s.provenance.value("set", json::object()) != req.overrides)
      s.detail = "other parameters";
    else if (s.provenance.value("psfcam_version", "") != PSFCAM_VERSION)
      s.detail = "another psfcam version";
    else if (s.provenance.value("input", json()) != fingerprint(session))
      s.detail = "the session changed";
    if (!s.detail.empty()) s.state = "stale";
  }
  return s;
}

bool needs_run(const TaskStatus& s) { return s.state != "ok" && s.state != "queued" && s.state != "running"; }

fs::path write_manifest(const Request& req, const std::vector<fs::path>& sessions, const json& scheduler) {
  fs::create_directories(req.work_dir);
  std::string stamp = utc_now();
  std::erase_if(stamp, [](char c) { return c == ':' || c == '-'; });
  const fs::path manifest =
      req.work_dir / (req.label + "-" + stamp + "-" + std::to_string(getpid()) + ".manifest.json");
  json list = json::array();
  for (const auto& s : sessions) list.push_back(s.string());
  write_json(manifest, {{"label", req.label},
                        {"set", req.overrides},
                        {"preset", req.overrides.value("preset", "balanced")},
                        {"psfcam_version", PSFCAM_VERSION},
                        {"psfcam", own_executable().string()},
                        {"created", utc_now()},
                        {"sessions", list}});
  for (std::size_t i = 0; i < sessions.size(); ++i) {
    const fs::path dir = result_dir(sessions[i], req.label);
    fs::create_directories(dir);
    write_json(dir / "provenance.json", {{"state", "queued"},
                                         {"label", req.label},
                                         {"set", req.overrides},
                                         {"preset", req.overrides.value("preset", "balanced")},
                                         {"psfcam_version", PSFCAM_VERSION},
                                         {"queued", utc_now()},
                                         {"manifest", manifest.string()},
                                         {"index", i},
                                         {"scheduler", scheduler}});
  }
  return manifest;
}

int run_task(const fs::path& manifest_path, std::size_t index) {
  const json manifest = read_json(manifest_path);
  if (!manifest.is_object())
    throw BatchError("--manifest", manifest_path.string() + " is not a batch manifest");
  const auto& sessions = manifest.at("sessions");
  if (index >= sessions.size())
    throw BatchError("--index", std::to_string(index) + " is outside the manifest's " +
                                    std::to_string(sessions.size()) + " task(s)");
  const fs::path session = sessions[index].get<std::string>();
  const std::string label = manifest.at("label");
  const fs::path dir = result_dir(session, label);
  fs::create_directories(dir);
  json prov = read_json(dir / "provenance.json");
  if (!prov.is_object()) prov = json::object();
  const auto started = std::chrono::steady_clock::now();
  prov.update({{"state", "running"},
               {"label", label},
               {"set", manifest.at("set")},
               {"psfcam_version", PSFCAM_VERSION},
               {"host", host_name()},
               {"pid", getpid()},
               {"started", utc_now()},
               {"input", fingerprint(session)},
               {"manifest", manifest_path.string()},
               {"index", index},
               {"log", (dir / "task.log").string()}});
  if (const char* job = std::getenv("SLURM_ARRAY_JOB_ID"))
    prov["scheduler"] = {{"kind", "slurm"}, {"job", std::string(job) + "_" + std::to_string(index)}};
  write_json(dir / "provenance.json", prov);
  std::error_code ec;
  fs::remove(dir / "report.json", ec);
  fs::remove(dir / "task.log", ec);

  int rc = 1;
  std::string error;
  try {
    const std::string mode = session_mode(session);
    std::vector<std::string> argv{manifest.value("psfcam", own_executable().string()),
                                  "--quiet",
                                  "process",
                                  process_command(mode),
                                  "--input",
                                  session.string(),
                                  "--out",
                                  dir.string()};
    std::vector<std::string> sets;
    flatten(manifest.at("set"), "", sets);
    for (const auto& s : sets) argv.insert(argv.end(), {"--set", s});
    prov["command"] = argv;
    rc = run_process(argv, dir / "task.log");
  } catch (const std::exception& e) {
    error = e.what();
    std::ofstream(dir / "task.log", std::ios::app) << "psfcam batch task: " << error << "\n";
  }
  prov.update(
      {{"state", rc == 0 ? "ok" : "failed"},
       {"exit_code", rc},
       {"finished", utc_now()},
       {"seconds", std::chrono::duration<double>(std::chrono::steady_clock::now() - started).count()}});
  if (!error.empty()) prov["error"] = error;
  write_json(dir / "provenance.json", prov);
  return rc == 0 ? 0 : 1;
}

int run_local(const fs::path& manifest_path, int parallel) {
  const json manifest = read_json(manifest_path);
  const std::size_t n = manifest.at("sessions").size();
  std::atomic<std::size_t> next{0};
  std::atomic<int> failures{0};
  std::mutex print_m;
  auto worker = [&] {
    for (std::size_t i = next++; i < n; i = next++) {
      int rc = 1;
      try {
        rc = run_task(manifest_path, i);
      } catch (const std::exception& e) {
        std::lock_guard lk(print_m);
        std::cerr << "psfcam batch: task " << i << ": " << e.what() << "\n";
      }
      if (rc != 0) ++failures;
      std::lock_guard lk(print_m);
      std::cout << "[" << i + 1 << "/" << n << "] " << manifest["sessions"][i].get<std::string>() << ": "
                << (rc == 0 ? "ok" : "FAILED") << "\n";
    }
  };
  std::vector<std::thread> threads;
  for (int t = 0; t < std::max(1, parallel); ++t) threads.emplace_back(worker);
  for (auto& t : threads) t.join();
  return failures;
}

std::string submit_slurm(const fs::path& manifest, const std::vector<std::string>& sbatch_args) {
  const json m = read_json(manifest);
  const std::size_t n = m.at("sessions").size();
  fs::path script = manifest;
  script.replace_extension(".sbatch");
  std::ofstream(script) << "#!/bin/sh\n# psfcam batch: one task per session of " << manifest.string() << "\n"
                        << "exec '" << m.at("psfcam").get<std::string>()
                        << "' --quiet batch task --manifest '" << manifest.string()
                        << "' --index \"$SLURM_ARRAY_TASK_ID\"\n";
  fs::path log = manifest;
  log.replace_extension();
  std::vector<std::string> argv{
      "sbatch", "--parsable", "--job-name=psfcam-" + m.at("label").get<std::string>(),
      "--array=0-" + std::to_string(n - 1), "--output=" + log.string() + "-%a.slurm.log"};
  argv.insert(argv.end(), sbatch_args.begin(), sbatch_args.end());
  argv.push_back(script.string());
  std::string out;
  const int rc = run_process(argv, {}, &out);
  const std::string id = out.substr(0, out.find_first_of(";\n"));
  if (rc != 0 || id.empty() || id.find_first_not_of("0123456789") != std::string::npos)
    throw std::runtime_error("sbatch failed (exit " + std::to_string(rc) + "): " + out);
  write_json(fs::path(manifest).concat(".job"), {{"job", id}, {"submitted", utc_now()}, {"tasks", n}});
  return id;
}

}  // namespace psfcam::tools::batch
