// Commands that talk to psfcamd: status, devices, plan, capture, abort, continue, jobs, sessions,
// get, raw, refocus, shutdown.
#include <fstream>
#include <iostream>
#include <memory>

#include "cli_util.hpp"
#include "commands.hpp"
#include "psfcam/proto/client.hpp"

namespace psfcam::tools {
namespace {

using nlohmann::json;

// Runs `body` with a connected client and maps failures to exit codes.
template <typename F>
int with_client(const GlobalOptions& opts, F&& body) {
  try {
    auto client = proto::Client::connect(opts.socket_path);
    return body(*client);
  } catch (const proto::ConnectionError& e) {
    std::cerr << "psfcam: " << e.what() << "\n";
    return kExitConnection;
  } catch (const proto::RpcError& e) {
    if (opts.json) {
      std::cout << json{{"error",
                         {{"code", static_cast<int>(e.code())}, {"message", e.what()}, {"data", e.data()}}}}
                       .dump(2)
                << "\n";
    } else {
      std::cerr << "psfcam: daemon error " << static_cast<int>(e.code()) << " (" << proto::to_string(e.code())
                << "): " << e.what() << "\n";
    }
    return kExitDaemonError;
  } catch (const std::invalid_argument& e) {
    std::cerr << "psfcam: " << e.what() << "\n";
    return kExitUsage;
  }
}

void print(const GlobalOptions& opts, const json& j, const std::function<void()>& human) {
  if (opts.json)
    std::cout << j.dump(2) << "\n";
  else
    human();
}

std::string fmt_value(const json& v) { return v.is_string() ? v.get<std::string>() : v.dump(); }

json capture_request(const std::string& mode, const std::vector<std::string>& sets,
                     const std::string& overflow, bool no_process, const std::string& preset = "") {
  json req{{"mode", mode}, {"params", parse_set(sets)}};
  if (!overflow.empty()) req["overflow"] = overflow;
  if (!preset.empty()) req["preset"] = preset;
  if (no_process) req["process"] = false;
  return req;
}

void print_plan(const json& plan) {
  std::cout << "mode " << plan["mode"].get<std::string>() << ": " << plan["frame_count"]
            << " frame(s), about " << plan["estimated_time_s"].get<double>() << " s, "
            << (plan["feasible"].get<bool>() ? "feasible" : "NOT feasible") << "\n";
  for (const auto& v : plan["violations"])
    std::cout << "  limit " << fmt_value(v["limit"]) << ": " << fmt_value(v["message"]) << "\n";
  for (const auto& s : plan["suggestions"]) std::cout << "  suggestion: " << fmt_value(s) << "\n";
  if (plan.contains("derived"))
    for (const auto& [k, v] : plan["derived"].items())
      std::cout << "  " << k << " = " << fmt_value(v) << "\n";
  for (const auto& f : plan["frames"]) {
    std::cout << "  frame " << f["index"] << "  t=" << fmt_value(f.value("time_s", json())) << " s";
    if (f.contains("actuator_mm")) std::cout << "  actuator=" << f["actuator_mm"] << " mm";
    if (f.contains("focus_distance_m")) std::cout << "  focus=" << fmt_value(f["focus_distance_m"]) << " m";
    if (!f.value("aperture_pattern", json()).is_null())
      std::cout << "  pattern=" << fmt_value(f["aperture_pattern"]);
    if (f.value("diffuser_in", false)) std::cout << "  diffuser in";
    std::cout << "\n";
  }
}

// Waits for the job's done event, drawing progress; returns the final job snapshot.
json wait_job(proto::Client& c, const std::string& job, const GlobalOptions& opts) {
  ProgressBar bar(!opts.quiet && !opts.json);
  for (;;) {
    auto n = c.next_notification(std::chrono::milliseconds(500));
    if (n) {
      const std::string m = n->value("method", "");
      const json& p = (*n)["params"];
      if (p.value("job", "") != job) continue;
      if (m == "event.progress") bar.update(p.value("fraction", 0.0), p.value("stage", ""));
      if (m == "event.warning" && !opts.json) {
        bar.finish();
        std::cerr << "warning: " << p.value("message", "") << "\n";
        if (p.value("code", "") == "waiting_for_user") std::cerr << "  (run: psfcam continue)\n";
      }
      if (m == "event.done") break;
    } else {
      const json st = c.call("job.status", {{"job", job}});
      if (st["state"] != "queued" && st["state"] != "running") break;
    }
  }
  bar.finish();
  return c.call("job.status", {{"job", job}});
}

int report_job(const json& st, const GlobalOptions& opts) {
  print(opts, st, [&] {
    std::cout << "job " << st["id"].get<std::string>() << " " << st["state"].get<std::string>() << "\n";
    if (!st["session"].is_null()) std::cout << "session " << st["session"].get<std::string>() << "\n";
    if (st["result"].is_object() && st["result"].contains("path"))
      std::cout << "folder " << st["result"]["path"].get<std::string>() << "\n";
    if (!st["error"].is_null()) std::cout << "error: " << st["error"]["message"].get<std::string>() << "\n";
    if (st["result"].is_object() && st["result"].contains("pipeline") &&
        st["result"]["pipeline"].contains("error"))
      std::cout << "pipeline: " << st["result"]["pipeline"]["error"]["message"].get<std::string>() << "\n";
  });
  return st["state"] == "done" ? kExitOk : kExitDaemonError;
}

struct CaptureArgs {
  std::string mode;
  std::vector<std::string> sets;
  std::string overflow;
  std::string preset;
  bool wait = false, no_process = false;
};

const CommandRegistrar status_cmd("status", [](CLI::App& app, const GlobalOptions& opts, int& rc) {
  auto* sub = app.add_subcommand("status", "daemon state, devices, counters, jobs");
  sub->callback([&opts, &rc] {
    rc = with_client(opts, [&](proto::Client& c) -> int {
      const json s = c.call("system.status");
      print(opts, s, [&] {
        std::cout << "state    " << s["state"].get<std::string>();
        if (!s["state_reason"].get<std::string>().empty())
          std::cout << " (" << s["state_reason"].get<std::string>() << ")";
        std::cout << "\nrig      " << s["rig"].get<std::string>() << "\nuptime   "
                  << static_cast<int>(s["uptime_s"].get<double>()) << " s\nclients  " << s["clients"]
                  << "\ndisk     " << static_cast<int>(s["free_disk_mb"].get<double>()) << " MiB free in "
                  << s["data_dir"].get<std::string>() << "\n";
        for (const auto& [n, d] : s["devices"].items())
          std::cout << "device   " << n << " (" << d["kind"].get<std::string>() << ", "
                    << d["backend"].get<std::string>() << ") "
                    << (d["connected"].get<bool>() ? "connected" : "NOT CONNECTED") << "\n";
        std::cout << "counters";
        for (const auto& [k, v] : s["counters"].items()) std::cout << " " << k << "=" << v;
        std::cout << "\n";
        for (const auto& j : s["jobs"])
          std::cout << "job      " << j["id"].get<std::string>() << " " << j["kind"].get<std::string>() << " "
                    << j["state"].get<std::string>() << " "
                    << static_cast<int>(j["progress"].get<double>() * 100) << " %\n";
      });
      return kExitOk;
    });
  });
});

const CommandRegistrar devices_cmd("devices", [](CLI::App& app, const GlobalOptions& opts, int& rc) {
  auto* sub = app.add_subcommand("devices", "list the rig's devices, or describe one");
  auto name = std::make_shared<std::string>();
  sub->add_option("name", *name, "device to describe");
  sub->callback([&opts, &rc, name] {
    rc = with_client(opts, [&](proto::Client& c) -> int {
      const json r = name->empty() ? c.call("device.list") : c.call("device.describe", {{"name", *name}});
      std::cout << r.dump(2) << "\n";
      return kExitOk;
    });
  });
});

const CommandRegistrar plan_cmd("plan", [](CLI::App& app, const GlobalOptions& opts, int& rc) {
  auto* sub = app.add_subcommand("plan", "dry run: the schedule, time and broken limits of a capture");
  auto a = std::make_shared<CaptureArgs>();
  sub->add_option("mode", a->mode, "sweep, coded_pair, coded_single, diffusion_pair")->required();
  sub->add_option("--set", a->sets, "mode parameter key=value (repeatable)");
  sub->callback([&opts, &rc, a] {
    rc = with_client(opts, [&](proto::Client& c) -> int {
      const json plan = c.call("capture.plan", capture_request(a->mode, a->sets, "", false));
      print(opts, plan, [&] { print_plan(plan); });
      return plan["feasible"].get<bool>() ? kExitOk : kExitFailure;
    });
  });
});

const CommandRegistrar capture_cmd("capture", [](CLI::App& app, const GlobalOptions& opts, int& rc) {
  auto* sub = app.add_subcommand("capture", "start a capture (returns the job id, or waits with --wait)");
  auto a = std::make_shared<CaptureArgs>();
  sub->add_option("mode", a->mode, "sweep, coded_pair, coded_single, diffusion_pair")->required();
  sub->add_option("--set", a->sets, "mode parameter key=value (repeatable)");
  sub->add_option("--overflow", a->overflow, "fail or drop (default drop)")
      ->check(CLI::IsMember({"fail", "drop"}));
  sub->add_flag("--no-process", a->no_process, "do not run the pipeline after the capture");
  add_preset_option(sub, a->preset);
  sub->add_flag("--wait", a->wait, "wait for the job, with a progress bar");
  sub->callback([&opts, &rc, a] {
    rc = with_client(opts, [&](proto::Client& c) -> int {
      if (a->wait) c.call("events.subscribe", {{"events", {"progress", "warning", "done"}}});
      const json r =
          c.call("capture.start", capture_request(a->mode, a->sets, a->overflow, a->no_process, a->preset));
      if (!a->wait) {
        print(opts, r, [&] {
          std::cout << "job " << r["job"].get<std::string>() << "\n";
          if (!r["session"].is_null()) std::cout << "session " << r["session"].get<std::string>() << "\n";
        });
        return kExitOk;
      }
      return report_job(wait_job(c, r["job"], opts), opts);
    });
  });
});

const CommandRegistrar abort_cmd("abort", [](CLI::App& app, const GlobalOptions& opts, int& rc) {
  auto* sub = app.add_subcommand("abort", "abort the running capture");
  sub->callback([&opts, &rc] {
    rc = with_client(opts, [&](proto::Client& c) -> int {
      const json r = c.call("capture.abort");
      print(opts, r, [&] {
        std::cout << (r["aborted"].get<bool>() ? "aborted " + r["job"].get<std::string>()
                                               : "no capture running")
                  << "\n";
      });
      return kExitOk;
    });
  });
});

const CommandRegistrar continue_cmd("continue", [](CLI::App& app, const GlobalOptions& opts, int& rc) {
  auto* sub = app.add_subcommand("continue", "resume a capture waiting for the user");
  sub->callback([&opts, &rc] {
    rc = with_client(opts, [&](proto::Client& c) -> int {
      const json r = c.call("capture.continue");
      print(opts, r, [&] { std::cout << "continued\n"; });
      return kExitOk;
    });
  });
});

const CommandRegistrar jobs_cmd("jobs", [](CLI::App& app, const GlobalOptions& opts, int& rc) {
  auto* sub = app.add_subcommand("jobs", "list jobs, or show/wait for one");
  auto id = std::make_shared<std::string>();
  auto wait = std::make_shared<bool>(false);
  sub->add_option("job", *id, "job id");
  sub->add_flag("--wait", *wait, "wait for the job to end");
  sub->callback([&opts, &rc, id, wait] {
    rc = with_client(opts, [&](proto::Client& c) -> int {
      if (id->empty()) {
        const json r = c.call("job.list");
        print(opts, r, [&] {
          for (const auto& j : r)
            std::cout << j["id"].get<std::string>() << "  " << j["kind"].get<std::string>() << "  "
                      << j["state"].get<std::string>() << "  " << fmt_value(j["session"]) << "\n";
        });
        return kExitOk;
      }
      if (*wait) {
        c.call("events.subscribe", {{"events", {"progress", "warning", "done"}}});
        return report_job(wait_job(c, *id, opts), opts);
      }
      return report_job(c.call("job.status", {{"job", *id}}), opts);
    });
  });
});

const CommandRegistrar sessions_cmd("sessions", [](CLI::App& app, const GlobalOptions& opts, int& rc) {
  auto* sub = app.add_subcommand("sessions", "list stored sessions, or describe one");
  auto id = std::make_shared<std::string>();
  sub->add_option("session", *id, "session id");
  sub->callback([&opts, &rc, id] {
    rc = with_client(opts, [&](proto::Client& c) -> int {
      if (!id->empty()) {
        std::cout << c.call("session.describe", {{"session", *id}}).dump(2) << "\n";
        return kExitOk;
      }
      const json r = c.call("session.list");
      print(opts, r, [&] {
        for (const auto& s : r)
          std::cout << s["session"].get<std::string>() << "  " << s["status"].get<std::string>() << "  "
                    << s["frames"] << " frames  " << s["bytes"] << " bytes\n";
      });
      return kExitOk;
    });
  });
});

const CommandRegistrar get_cmd("get", [](CLI::App& app, const GlobalOptions& opts, int& rc) {
  auto* sub = app.add_subcommand("get", "download a session file (streamed in chunks)");
  auto args = std::make_shared<std::array<std::string, 3>>();
  sub->add_option("session", (*args)[0])->required();
  sub->add_option("file", (*args)[1], "path inside the session, e.g. frames.tif")->required();
  sub->add_option("dest", (*args)[2], "local file to write")->required();
  sub->callback([&opts, &rc, args] {
    rc = with_client(opts, [&](proto::Client& c) -> int {
      const std::string tmp = (*args)[2] + ".part";
      std::ofstream out(tmp, std::ios::binary | std::ios::trunc);
      if (!out) {
        std::cerr << "psfcam: cannot write " << tmp << "\n";
        return kExitFailure;
      }
      ProgressBar bar(!opts.quiet && !opts.json);
      std::uint64_t offset = 0, size = 0;
      for (;;) {
        const json r =
            c.call("session.read",
                   {{"session", (*args)[0]}, {"file", (*args)[1]}, {"offset", offset}, {"length", 262144}});
        const std::string data = proto::base64_decode(r["data"].get<std::string>());
        out.write(data.data(), static_cast<std::streamsize>(data.size()));
        offset += data.size();
        size = r["size"];
        bar.update(size ? static_cast<double>(offset) / static_cast<double>(size) : 1.0, (*args)[1]);
        if (r["eof"].get<bool>() || data.empty()) break;
      }
      out.close();
      if (!out) {
        std::cerr << "psfcam: writing " << tmp << " failed (disk full?)\n";
        return kExitFailure;
      }
      std::rename(tmp.c_str(), (*args)[2].c_str());
      bar.finish();
      print(opts, json{{"bytes", offset}, {"dest", (*args)[2]}},
            [&] { std::cout << offset << " bytes -> " << (*args)[2] << "\n"; });
      return kExitOk;
    });
  });
});

const CommandRegistrar raw_cmd("raw", [](CLI::App& app, const GlobalOptions& opts, int& rc) {
  auto* sub = app.add_subcommand("raw", "send one JSON-RPC request line as given and print the reply");
  auto line = std::make_shared<std::string>();
  sub->add_option("json", *line,
                  "the request, e.g. '{\"jsonrpc\":\"2.0\",\"id\":1,\"method\":\"system.status\"}'")
      ->required();
  sub->callback([&opts, &rc, line] {
    rc = with_client(opts, [&](proto::Client& c) -> int {
      const std::string reply = c.call_raw(*line);
      std::cout << reply << "\n";
      const json j = json::parse(reply, nullptr, false);
      return !j.is_discarded() && j.contains("error") ? kExitDaemonError : kExitOk;
    });
  });
});

const CommandRegistrar refocus_cmd("refocus", [](CLI::App& app, const GlobalOptions& opts, int& rc) {
  auto* sub = app.add_subcommand("refocus", "frame sequence to refocus a sweep session on pixel (x, y)");
  auto args = std::make_shared<std::tuple<std::string, int, int, int>>("", 0, 0, -1);
  sub->add_option("session", std::get<0>(*args))->required();
  sub->add_option("x", std::get<1>(*args))->required()->check(CLI::NonNegativeNumber);
  sub->add_option("y", std::get<2>(*args))->required()->check(CLI::NonNegativeNumber);
  sub->add_option("--current", std::get<3>(*args), "frame shown now");
  sub->callback([&opts, &rc, args] {
    rc = with_client(opts, [&](proto::Client& c) -> int {
      json p{{"session", std::get<0>(*args)}, {"x", std::get<1>(*args)}, {"y", std::get<2>(*args)}};
      if (std::get<3>(*args) >= 0) p["current"] = std::get<3>(*args);
      const json r = c.call("pipeline.refocus", p);
      print(opts, r, [&] {
        std::cout << "target frame " << r["target"] << "\nframes";
        for (const auto& f : r["frames"]) std::cout << " " << f;
        std::cout << "\n";
      });
      return kExitOk;
    });
  });
});

const CommandRegistrar shutdown_cmd("shutdown", [](CLI::App& app, const GlobalOptions& opts, int& rc) {
  auto* sub = app.add_subcommand("shutdown", "stop the daemon cleanly");
  sub->callback([&opts, &rc] {
    rc = with_client(opts, [&](proto::Client& c) -> int {
      c.call("system.shutdown");
      print(opts, json{{"stopping", true}}, [] { std::cout << "stopping\n"; });
      return kExitOk;
    });
  });
});

}  // namespace
}  // namespace psfcam::tools
