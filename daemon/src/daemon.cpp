#include "psfcam/daemon/daemon.hpp"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <cctype>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <future>

#include "psfcam/daemon/budgets.hpp"
#include "psfcam/daemon/device_settings.hpp"
#include "psfcam/daemon/job_cost.hpp"
#include "psfcam/daemon/pattern_files.hpp"
#include "psfcam/daemon/sequencer.hpp"
#include "psfcam/imageio/imageio.hpp"
#include "psfcam/pipeline/coded/aperture_jobs.hpp"
#include "psfcam/pipeline/presets.hpp"
#include "psfcam/pipeline/session_runner.hpp"
#include "psfcam/pipeline/sweep/refocus.hpp"
#include "psfcam/proto/protocol.hpp"

namespace psfcam::daemon {
namespace fs = std::filesystem;
using nlohmann::json;
using proto::ErrorCode;
using proto::RpcError;

namespace {

std::int64_t steady_ns() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
             std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

// The request field a pipeline error names: pipeline parsers already say "params.<key>" for the
// request's own parameters; other fields are relative to the request's params.
std::string params_field(const std::string& field) {
  return field.rfind("params.", 0) == 0 ? field : "params." + field;
}

RpcError from_device_error(const drivers::DeviceError& e) {
  return RpcError(
      e.kind() == drivers::ErrorKind::invalid_setting ? ErrorCode::invalid_params : ErrorCode::device_error,
      e.device() + ": " + e.what(),
      {{"device", e.device()},
       {"kind", drivers::to_string(e.kind())},
       {"field", e.field().empty() ? json() : json("params.settings." + e.field())}});
}

// A capture error's wire code: the code of the same name.
ErrorCode code_of(CaptureError::Kind kind) {
  switch (kind) {
    case CaptureError::Kind::invalid_params:
      return ErrorCode::invalid_params;
    case CaptureError::Kind::limit_exceeded:
      return ErrorCode::limit_exceeded;
    case CaptureError::Kind::not_found:
      return ErrorCode::not_found;
    case CaptureError::Kind::busy:
      return ErrorCode::busy;
    case CaptureError::Kind::invalid_state:
      return ErrorCode::invalid_state;
    case CaptureError::Kind::device_error:
      return ErrorCode::device_error;
    case CaptureError::Kind::io_error:
      return ErrorCode::io_error;
    case CaptureError::Kind::cancelled:
      return ErrorCode::cancelled;
  }
  return ErrorCode::internal_error;
}

RpcError from_session_error(const SessionError& e) {
  switch (e.kind()) {
    case SessionError::Kind::not_found:
      return RpcError(ErrorCode::not_found, e.what(), {{"field", "params." + e.field()}});
    case SessionError::Kind::invalid_path:
      return RpcError(ErrorCode::invalid_params, e.what(), {{"field", "params." + e.field()}});
    case SessionError::Kind::busy:
      return RpcError(ErrorCode::busy, e.what(), {{"field", "params." + e.field()}});
    case SessionError::Kind::io:
      break;
  }
  return RpcError(ErrorCode::io_error, e.what(), {{"field", "params." + e.field()}});
}

// Names aperture.optimize writes under <data_dir>/apertures/: one plain file name component.
bool valid_out_name(const std::string& name) {
  if (name.empty() || name.size() > 64 || !std::isalnum(static_cast<unsigned char>(name[0]))) return false;
  return std::all_of(name.begin(), name.end(),
                     [](unsigned char c) { return std::isalnum(c) || c == '.' || c == '_' || c == '-'; });
}

// The searches' cost is population × generations criterion evaluations; refused past the budget
// before the job is queued (defaults: 4000 × 80 single, 1000 × 30 pair).
void check_optimize_budget(const json& q) {
  const bool pair = q.value("pair", false);
  const double population = q.value("population", pair ? 1000 : 4000),
               generations = q.value("generations", pair ? 30 : 80);
  const double budget = pair ? kMaxPairEvaluations : kMaxSingleEvaluations;
  if (population * generations > budget)
    throw RpcError(ErrorCode::limit_exceeded,
                   std::string(pair ? "max_pair_evaluations" : "max_single_evaluations") +
                       ": population x generations = " +
                       std::to_string(static_cast<long long>(population * generations)) +
                       " evaluations, the limit is " + std::to_string(static_cast<long long>(budget)),
                   {{"limit", pair ? "max_pair_evaluations" : "max_single_evaluations"},
                    {"value", budget},
                    {"field", "params.population"}});
}

// A TIFF's shape, or an empty one when it cannot be read (the reader then names the problem).
imageio::TiffShape tiff_shape_or_empty(const fs::path& file) {
  try {
    return imageio::tiff_shape(file);
  } catch (const imageio::ImageIoError&) {
    return {};
  }
}

}  // namespace

RpcError to_rpc_error(const CaptureError& e) {
  // Null when the error names nothing: a reply then carries {} (make_error), a job record null.
  json data = e.data();
  if (!e.field().empty()) data["field"] = e.field();
  return RpcError(code_of(e.kind()), e.what(), std::move(data));
}

JobFailure job_failure(const std::exception& e) {
  if (const auto* c = dynamic_cast<const CaptureError*>(&e)) return job_failure(to_rpc_error(*c));
  if (const auto* r = dynamic_cast<const RpcError*>(&e))
    return {{{"code", static_cast<int>(r->code())}, {"message", r->what()}, {"data", r->data()}},
            r->code() == ErrorCode::cancelled};
  return {{{"code", static_cast<int>(ErrorCode::internal_error)},
           {"message", e.what()},
           {"data", json::object()}},
          false};
}

// pipeline.run's memory, from frames.tif's directories and the params, before the job is queued.
void Daemon::check_pipeline_cost(const std::string& mode, const fs::path& dir, const json& params) const {
  const imageio::TiffShape frames = tiff_shape_or_empty(dir / "frames.tif");
  try {
    check_job_bytes("pipeline.run", pipeline_run_cost(mode, frames, params), cfg_.limits.max_job_bytes,
                    "params.params");
  } catch (const CaptureError& e) {
    json data = e.data();
    data["session"] = dir.filename().string();
    throw CaptureError(e.kind(), e.field(), e.what(), data);
  }
}

Daemon::Daemon(config::DaemonConfig cfg) : cfg_(std::move(cfg)), store_(cfg_.data_dir) {
  started_s_ = now_s();
  state_.set_listener([this](State a, State b, const std::string& r) { on_state(a, b, r); });
}

Daemon::~Daemon() { stop(); }

void Daemon::on_state(State from, State to, const std::string& reason) {
  spdlog::info("state {} -> {}{}{}", to_string(from), to_string(to), reason.empty() ? "" : ": ", reason);
  auto job = jobs_ ? jobs_->running_capture() : nullptr;
  events_.publish("state", {{"state", to_string(to)},
                            {"previous", to_string(from)},
                            {"reason", reason},
                            {"job", job ? json(job->id) : json()}});
}

void Daemon::start() {
  const auto recovered = store_.recover();
  for (const auto& id : recovered) spdlog::warn("session {} was cut off by a crash: marked incomplete", id);
  jobs_ = std::make_unique<Jobs>(static_cast<std::size_t>(cfg_.limits.max_queued_jobs), job_failure,
                                 [this](const json& snap) {
                                   events_.publish("done", {{"job", snap["id"]},
                                                            {"kind", snap["kind"]},
                                                            {"state", snap["state"]},
                                                            {"session", snap["session"]},
                                                            {"result", snap["result"]},
                                                            {"error", snap["error"]}});
                                 });
  try {
    rig_ = drivers::make_rig(cfg_.rig);
  } catch (const drivers::DeviceError& e) {
    throw config::ConfigError(cfg_.rig_source.string(), e.field(), e.what());
  }
  for (auto* d : devices()) {
    try {
      d->connect();
    } catch (const drivers::DeviceError& e) {
      enter_fault(d->name(), e.what());
    }
  }
  if (rig_.focus && state_.state() != State::fault) {
    try {
      rig_.focus->park();
    } catch (const drivers::DeviceError& e) {
      enter_fault(rig_.focus->name(), std::string("parking failed: ") + e.what());
    }
  }
  monitor_beat_ns_ = steady_ns();
  monitor_ = std::thread([this] { monitor_devices(); });
  spdlog::info("rig '{}' ready with {} device(s); data dir {}", cfg_.rig.value("name", "?"), devices().size(),
               cfg_.data_dir.string());
}

void Daemon::stop() {
  if (stopping_.exchange(true)) return;
  {
    std::lock_guard lk(continue_m_);
    continue_cv_.notify_all();
  }
  pool_.stop();  // the file requests in progress finish; queued ones are answered "shutting down"
  if (jobs_) jobs_->stop();
  if (monitor_.joinable()) monitor_.join();
  try {
    if (rig_.camera && rig_.camera->streaming()) rig_.camera->stop();
    if (rig_.focus && rig_.focus->connected()) {
      rig_.focus->stop();
      rig_.focus->park();
    }
  } catch (const std::exception& e) {
    spdlog::warn("while stopping: {}", e.what());
  }
  for (auto* d : devices()) {
    try {
      d->disconnect();
    } catch (...) {
    }
  }
}

void Daemon::request_shutdown(const std::string& why) {
  spdlog::info("shutdown requested: {}", why);
  if (on_shutdown_) on_shutdown_();
}

std::vector<drivers::Device*> Daemon::devices() {
  std::vector<drivers::Device*> out;
  for (drivers::Device* d : std::initializer_list<drivers::Device*>{
           rig_.camera.get(), rig_.focus.get(), rig_.aperture.get(), rig_.trigger.get(), rig_.diffuser.get()})
    if (d) out.push_back(d);
  return out;
}

drivers::Device* Daemon::device(const std::string& name) {
  for (auto* d : devices())
    if (d->name() == name) return d;
  std::string names;
  for (auto* d : devices()) names += (names.empty() ? "" : ", ") + d->name();
  throw RpcError(ErrorCode::not_found, "no device '" + name + "' (this rig has: " + names + ")",
                 {{"field", "params.name"}, {"device", name}});
}

// A device command from a client while a capture is queued or running would change the rig under
// it: refused. Called with device_m_ held, so no capture can be submitted before the command runs.
void Daemon::refuse_during_capture(const std::string& method) const {
  if (const auto job = jobs_->running_capture())
    throw RpcError(ErrorCode::invalid_state,
                   method + " is not allowed while a capture is running (job " + job->id + ")",
                   {{"state", "capturing"}, {"job", job->id}});
}

void Daemon::enter_fault(const std::string& device, const std::string& reason) {
  {
    std::lock_guard lk(session_m_);
    fault_device_ = device;
  }
  if (state_.state() != State::fault) state_.transition(State::fault, device + ": " + reason);
}

double Daemon::monitor_age_s() const {
  const std::int64_t now = steady_ns();
  return static_cast<double>(now - monitor_beat_ns_.load()) * 1e-9;
}

// Watches device health: a device that stops answering while idle puts the daemon in fault; in
// fault, reconnects every second and returns to idle (actuator parked) once every device is back.
void Daemon::monitor_devices() {
  int fault_rounds = 0;  // rounds seen in fault: a reconnection is tried every fourth (1 s)
  while (!stopping_) {
    monitor_beat_ns_ = steady_ns();
    std::this_thread::sleep_for(std::chrono::milliseconds(250));
    if (stopping_) break;
    const State s = state_.state();
    if (s == State::idle) {
      for (auto* d : devices())
        if (!d->connected()) {
          enter_fault(d->name(), "stopped responding");
          break;
        }
    } else if (s == State::fault && !jobs_->capture_busy()) {
      // No capture starts in fault, so the reconnection and the parking need no device_m_ (which
      // a hung device would then hold against every client's device command).
      if (++fault_rounds % 4) continue;
      bool all = true;
      for (auto* d : devices()) {
        if (d->connected()) continue;
        try {
          d->connect();
          spdlog::info("{} reconnected", d->name());
        } catch (const std::exception& e) {
          all = false;
        }
        all = all && d->connected();
      }
      if (all) {
        try {
          if (rig_.focus) rig_.focus->park();
          {
            std::lock_guard lk(session_m_);
            fault_device_.clear();
          }
          state_.transition(State::idle, "devices reconnected");
        } catch (const std::exception& e) {
          spdlog::warn("recovery: {}", e.what());
        }
      }
    }
  }
}

json Daemon::capabilities() const {
  json methods = json::array(), events = json::array(), modes = json::array();
  for (const auto& [m, v] : proto::method_schema()["methods"].items()) methods.push_back(m);
  for (const auto& [e, v] : proto::method_schema()["events"].items()) events.push_back(e);
  for (const auto& [m, v] : proto::method_schema()["capture_modes"].items()) modes.push_back(m);
  json devs = json::object();
  for (auto* d : const_cast<Daemon*>(this)->devices())
    devs[d->name()] = {{"kind", d->kind()}, {"backend", d->backend()}};
  return {{"modes", modes},
          {"methods", methods},
          {"events", events},
          {"backends", drivers::compiled_backends()},
          {"devices", devs}};
}

json Daemon::status() {
  json devs = json::object();
  for (auto* d : devices())
    devs[d->name()] = {{"kind", d->kind()}, {"backend", d->backend()}, {"connected", d->connected()}};
  std::string fault_device;
  json trigger_latency;
  {
    std::lock_guard lk(session_m_);
    fault_device = fault_device_;
    trigger_latency = last_trigger_latency_;
  }
  const State s = state_.state();
  json active = json::array();
  for (const auto& j : jobs_->list())
    if (j["state"] == "queued" || j["state"] == "running") active.push_back(j);
  return {{"state", to_string(s)},
          {"state_reason", state_.reason()},
          {"fault", s == State::fault ? json{{"device", fault_device}, {"reason", state_.reason()}} : json()},
          {"devices", devs},
          {"counters", counters_.to_json()},
          {"jobs", active},
          {"clients", clients_.load()},
          {"trigger_latency", trigger_latency},
          {"uptime_s", now_s() - started_s_},
          {"data_dir", cfg_.data_dir.string()},
          {"free_disk_mb", store_.free_mb()},
          {"rig", cfg_.rig.value("name", "")}};
}

std::string Daemon::handle(const std::string& line, ClientInfo& client) {
  // Shared: the worker that answers may still be inside set_value when this thread wakes.
  auto done = std::make_shared<std::promise<std::string>>();
  auto reply = done->get_future();
  handle(line, client, [done](std::string r) { done->set_value(std::move(r)); });
  return reply.get();
}

void Daemon::handle(const std::string& line, ClientInfo& client, Reply reply) {
  ++counters_.requests;
  json id = nullptr;
  proto::Request req;
  try {
    req = proto::parse_request(line, &id,
                               {cfg_.limits.max_depth, cfg_.limits.max_keys, cfg_.limits.max_array_length,
                                cfg_.limits.max_string_bytes});
  } catch (const RpcError& e) {
    ++counters_.errors;
    return reply(proto::make_error(id, e.code(), e.what(), e.data()));
  }
  const bool allowed = client.authenticated && !(client.read_only && !proto::is_read_only(req.method));
  if (allowed && runs_on_pool(req.method)) {
    auto shared = std::make_shared<Reply>(std::move(reply));
    auto r = std::make_shared<proto::Request>(std::move(req));
    pool_.post(
        [this, r, shared] {
          (*shared)(answer(*r, [&] {
            ClientInfo no_client;  // pool handlers read files only, never the connection
            return dispatch(r->method, proto::validate_params(r->method, r->params), no_client);
          }));
        },
        [this, r, shared] {
          (*shared)(answer(*r, []() -> json {
            throw RpcError(ErrorCode::invalid_state, "the daemon is shutting down", {{"state", "stopping"}});
          }));
        });
    return;
  }
  reply(answer(req, [&] {
    if (!client.authenticated && req.method != "system.hello")
      throw RpcError(ErrorCode::unauthorized,
                     "this TCP connection must start with system.hello carrying the token",
                     {{"field", "params.token"}});
    if (client.read_only && !proto::is_read_only(req.method) &&
        proto::method_schema()["methods"].contains(req.method))
      throw RpcError(ErrorCode::unauthorized,
                     req.method + " changes state: send system.hello with the token first",
                     {{"field", "params.token"}, {"method", req.method}});
    return dispatch(req.method, proto::validate_params(req.method, req.params), client);
  }));
}

bool Daemon::runs_on_pool(const std::string& method) {
  const auto it = methods().find(method);
  return it != methods().end() && it->second.on_pool;
}

// The reply line for a request whose result `work` computes, every error mapped to its code.
std::string Daemon::answer(const proto::Request& req, const std::function<json()>& work) {
  try {
    json result = work();
    if (req.is_notification) return "";
    return proto::make_response(req.id, result);
  } catch (const RpcError& e) {
    ++counters_.errors;
    if (req.is_notification) return "";
    return proto::make_error(req.id, e.code(), e.what(), e.data());
  } catch (const CaptureError& e) {
    ++counters_.errors;
    const RpcError r = to_rpc_error(e);
    return req.is_notification ? "" : proto::make_error(req.id, r.code(), r.what(), r.data());
  } catch (const drivers::DeviceError& e) {
    ++counters_.errors;
    if (e.kind() == drivers::ErrorKind::lost) enter_fault(e.device(), e.what());
    const RpcError r = from_device_error(e);
    return req.is_notification ? "" : proto::make_error(req.id, r.code(), r.what(), r.data());
  } catch (const SessionError& e) {
    ++counters_.errors;
    const RpcError r = from_session_error(e);
    return req.is_notification ? "" : proto::make_error(req.id, r.code(), r.what(), r.data());
  } catch (const std::exception& e) {
    ++counters_.errors;
    spdlog::error("internal error in {}: {}", req.method, e.what());
    return req.is_notification ? ""
                               : proto::make_error(req.id, ErrorCode::internal_error,
                                                   std::string("internal error: ") + e.what());
  }
}

void Daemon::client_disconnected(const ClientInfo& client) { events_.unsubscribe(client.id); }

// The methods: one handler each, keyed by the name proto/schema/methods.json gives it (a unit test
// checks that the two lists are the same). `on_pool`: the handler reads client-named files and runs
// on the request pool, never on a socket thread (a slow disk holds up only the connection that asked).
const std::map<std::string, Daemon::Method>& Daemon::methods() {
  static const std::map<std::string, Method> table = {
      {"system.hello", {&Daemon::m_system_hello, false}},
      {"system.status", {&Daemon::m_system_status, false}},
      {"system.shutdown", {&Daemon::m_system_shutdown, false}},
      {"device.list", {&Daemon::m_device_list, false}},
      {"device.describe", {&Daemon::m_device_describe, false}},
      {"device.get", {&Daemon::m_device_get, false}},
      {"device.set", {&Daemon::m_device_set, false}},
      {"capture.plan", {&Daemon::m_capture_plan, false}},
      {"capture.start", {&Daemon::m_capture_start, false}},
      {"capture.abort", {&Daemon::m_capture_abort, false}},
      {"capture.continue", {&Daemon::m_capture_continue, false}},
      {"job.status", {&Daemon::m_job_status, false}},
      {"job.list", {&Daemon::m_job_list, false}},
      {"job.cancel", {&Daemon::m_job_cancel, false}},
      {"events.subscribe", {&Daemon::m_events_subscribe, false}},
      {"session.list", {&Daemon::m_session_list, false}},
      {"session.describe", {&Daemon::m_session_describe, false}},
      {"session.delete", {&Daemon::m_session_delete, false}},
      {"pipeline.run", {&Daemon::m_pipeline_run, false}},
      {"aperture.upload", {&Daemon::m_aperture_upload, false}},
      {"aperture.select", {&Daemon::m_aperture_select, false}},
      {"aperture.optimize", {&Daemon::m_aperture_optimize, false}},
      {"session.read", {&Daemon::m_session_read, true}},
      {"pipeline.refocus", {&Daemon::m_pipeline_refocus, true}},
      {"aperture.evaluate", {&Daemon::m_aperture_evaluate, true}},
  };
  return table;
}

json Daemon::dispatch(const std::string& m, const json& p, ClientInfo& client) {
  const auto it = methods().find(m);
  if (it == methods().end())
    throw RpcError(ErrorCode::method_not_found, "unknown method '" + m + "'", {{"method", m}});
  return (this->*it->second.handler)(p, client);
}

json Daemon::m_system_hello(const json& p, ClientInfo& client) {
  if (client.tcp) {
    if (cfg_.tcp_token.empty() || !proto::constant_time_equal(cfg_.tcp_token, p.value("token", ""))) {
      ++client.failed_auth;
      throw RpcError(ErrorCode::unauthorized, "missing or wrong token", {{"field", "params.token"}});
    }
    client.authenticated = true;
    client.read_only = false;
  }
  client.name = p.value("client", "");
  return {{"protocol", proto::kProtocolVersion},
          {"daemon", "psfcamd"},
          {"daemon_version", PSFCAM_VERSION},
          {"capabilities", capabilities()},
          {"limits",
           {{"max_message_bytes", cfg_.limits.max_message_bytes},
            {"max_clients", cfg_.limits.max_clients},
            {"max_queued_jobs", cfg_.limits.max_queued_jobs},
            {"max_frames_per_stack", cfg_.limits.max_frames_per_stack},
            {"min_free_disk_mb", cfg_.limits.min_free_disk_mb}}}};
}

json Daemon::m_system_status(const json& /*p*/, ClientInfo& /*client*/) { return status(); }

json Daemon::m_system_shutdown(const json& /*p*/, ClientInfo& client) {
  request_shutdown("system.shutdown from client " +
                   (client.name.empty() ? std::to_string(client.id) : client.name));
  return {{"stopping", true}};
}

json Daemon::m_device_list(const json& /*p*/, ClientInfo& /*client*/) {
  json out = json::array();
  for (auto* d : devices())
    out.push_back(
        {{"name", d->name()}, {"kind", d->kind()}, {"backend", d->backend()}, {"connected", d->connected()}});
  return out;
}

json Daemon::m_device_describe(const json& p, ClientInfo& /*client*/) {
  return device(p["name"])->describe();
}

json Daemon::m_device_get(const json& p, ClientInfo& /*client*/) { return device(p["name"])->get(); }

json Daemon::m_device_set(const json& p, ClientInfo& /*client*/) {
  drivers::Device* d = device(p["name"]);
  check_device_settings(rig_, *d, p["settings"]);
  std::lock_guard dev(device_m_);  // no capture may start between the checks and the command
  const State s = state_.state();
  // Fault injection (mock rigs) is the one setting a running capture may receive.
  const bool fault_injection = p["settings"].contains("inject_fault");
  if (s != State::idle && s != State::fault && !fault_injection)
    throw RpcError(ErrorCode::invalid_state, std::string("device.set is not allowed while ") + to_string(s),
                   {{"state", to_string(s)}});
  // A capture is queued or running before its state changes: refused too.
  if (const auto job = jobs_->running_capture(); job && !fault_injection)
    throw RpcError(ErrorCode::invalid_state,
                   "device.set is not allowed while a capture is running (job " + job->id + ")",
                   {{"state", "capturing"}, {"job", job->id}});
  d->set(p["settings"]);
  return d->get();
}

json Daemon::m_capture_plan(const json& p, ClientInfo& /*client*/) {
  const CaptureRequest req = parse_capture_request(p);
  return plan_capture(req, cfg_, rig_, store_.free_mb());
}

json Daemon::m_capture_start(const json& p, ClientInfo& /*client*/) {
  const CaptureRequest req = parse_capture_request(p);
  if (req.process)
    pipeline_params(req.mode, req.preset, json::object());  // a preset the mode lacks is refused now
  std::unique_lock dev(device_m_);  // the checks and the submission, against device commands
  const State s = state_.state();
  if (jobs_->capture_busy()) {
    auto j = jobs_->running_capture();
    throw RpcError(ErrorCode::busy, "a capture is already running (job " + j->id + ")", {{"job", j->id}});
  }
  if (s == State::fault)
    throw RpcError(ErrorCode::invalid_state, "the daemon is in fault: " + state_.reason(),
                   {{"state", "fault"}});
  if (s != State::idle)
    throw RpcError(ErrorCode::busy, std::string("the daemon is ") + to_string(s), {{"state", to_string(s)}});
  // Refuse an infeasible plan now, not from the job: the client gets the reason in the reply.
  const json plan = plan_capture(req, cfg_, rig_, store_.free_mb());
  if (!plan["feasible"].get<bool>()) {
    const auto& first = plan["violations"][0];
    const std::string limit = first["limit"];
    throw RpcError(limit == "max_frames_per_stack" || limit == "min_free_disk_mb" ? ErrorCode::limit_exceeded
                                                                                  : ErrorCode::invalid_params,
                   "the plan is not feasible: " + first["message"].get<std::string>() +
                       " (capture.plan lists every limit)",
                   {{"limit", limit}, {"field", "params.params"}, {"violations", plan["violations"]}});
  }
  auto job = jobs_->submit("capture", "capture", [this, req](Job& j) { return capture_job(j, req); });
  dev.unlock();
  // Wait briefly for the session id so the reply can carry it.
  const json snap = jobs_->wait_for_session(*job, std::chrono::seconds(1));
  return {{"job", job->id}, {"session", snap["session"]}};
}

json Daemon::m_capture_abort(const json& /*p*/, ClientInfo& /*client*/) {
  auto job = jobs_->running_capture();
  if (!job) {
    if (state_.state() != State::idle && state_.state() != State::fault)
      state_.transition(State::idle, "aborted");
    return {{"aborted", false}, {"job", nullptr}};
  }
  jobs_->cancel(job->id);
  {
    std::lock_guard lk(continue_m_);
    continue_cv_.notify_all();
  }
  return {{"aborted", true}, {"job", job->id}};
}

json Daemon::m_capture_continue(const json& /*p*/, ClientInfo& /*client*/) {
  if (state_.state() != State::waiting_for_user)
    throw RpcError(ErrorCode::invalid_state,
                   std::string("nothing is waiting for the user (state ") + to_string(state_.state()) + ")",
                   {{"state", to_string(state_.state())}});
  {
    std::lock_guard lk(continue_m_);
    continue_flag_ = true;
  }
  continue_cv_.notify_all();
  auto job = jobs_->running_capture();
  return {{"continued", true}, {"job", job ? json(job->id) : json()}};
}

json Daemon::m_job_status(const json& p, ClientInfo& /*client*/) { return jobs_->status(p["job"]); }

json Daemon::m_job_list(const json& /*p*/, ClientInfo& /*client*/) { return jobs_->list(); }

json Daemon::m_job_cancel(const json& p, ClientInfo& /*client*/) {
  const bool c = jobs_->cancel(p["job"]);
  std::lock_guard lk(continue_m_);
  continue_cv_.notify_all();
  return {{"cancelled", c}};
}

json Daemon::m_events_subscribe(const json& p, ClientInfo& client) {
  std::set<std::string> kinds;
  if (p.contains("events"))
    for (const auto& k : p["events"]) kinds.insert(k.get<std::string>());
  else
    kinds = EventBus::kinds();
  events_.subscribe(client.id, kinds, client.sink);
  return {{"subscribed", kinds}};
}

json Daemon::m_session_list(const json& p, ClientInfo& /*client*/) {
  return store_.list(p["limit"].get<std::size_t>());
}

json Daemon::m_session_describe(const json& p, ClientInfo& /*client*/) {
  return store_.describe(p["session"]);
}

json Daemon::m_session_delete(const json& p, ClientInfo& /*client*/) {
  std::string active;
  {
    std::lock_guard lk(session_m_);
    active = active_session_;
  }
  store_.remove(p["session"], active);
  return {{"deleted", true}};
}

json Daemon::m_pipeline_run(const json& p, ClientInfo& /*client*/) {
  const std::string id = p["session"];
  const fs::path dir = store_.path_of(id);
  const json meta = store_.read_meta(id);
  const std::string mode = meta.value("mode", "");
  const json params = pipeline_params(mode, p.value("preset", ""), p.value("params", json::object()));
  check_pipeline_cost(mode, dir, params);
  auto job = jobs_->submit(
      "pipeline", "compute",
      [this, mode, dir, id, params](Job& j) {
        return processing_job(j, mode, id, dir.string(), params, nullptr);
      },
      id);
  return {{"job", job->id}};
}

json Daemon::m_aperture_upload(const json& p, ClientInfo& /*client*/) {
  if (!rig_.aperture)
    throw RpcError(ErrorCode::not_found, "this rig has no aperture modulator", {{"field", "params.slot"}});
  const cv::Mat pat = p["pattern"].is_array() ? pattern_from_rows(p["pattern"], "params.pattern")
                                              : resolve_pattern(p["pattern"], cfg_, "params.pattern");
  if (pat.empty())
    throw RpcError(ErrorCode::invalid_params, "params.pattern: 'open' cannot be uploaded",
                   {{"field", "params.pattern"}});
  std::lock_guard dev(device_m_);
  refuse_during_capture("aperture.upload");
  rig_.aperture->upload(p["slot"], pat);
  return {{"slot", p["slot"]}, {"size", pat.rows}};
}

json Daemon::m_aperture_select(const json& p, ClientInfo& /*client*/) {
  if (!rig_.aperture)
    throw RpcError(ErrorCode::not_found, "this rig has no aperture modulator", {{"field", "params.slot"}});
  std::lock_guard dev(device_m_);
  refuse_during_capture("aperture.select");
  const auto t = rig_.aperture->select(p["slot"]);
  return {{"slot", p["slot"]}, {"stable_at_ns", t}};
}

json Daemon::m_aperture_optimize(const json& p, ClientInfo& /*client*/) {
  json q = p;
  check_optimize_budget(q);
  if (q.contains("out")) {
    const std::string name = q["out"];
    if (!valid_out_name(name))
      throw RpcError(
          ErrorCode::invalid_params,
          "params.out: expected a plain name of letters, digits, '.', '_' or '-' (at most 64, starting "
          "with a letter or digit), stored under the data dir's apertures/",
          {{"field", "params.out"}});
    store_.ensure_dir("apertures");
    q["out"] = (store_.root() / "apertures" / (name + ".json")).string();
  }
  auto job = jobs_->submit("aperture.optimize", "compute", [this, q](Job& j) {
    try {
      return pipeline::optimize_aperture(
          q,
          [this, &j](double f, const json& info) {
            jobs_->update(j, f, "generation " + std::to_string(info.value("generation", 0)));
            events_.publish("progress", {{"job", j.id},
                                         {"kind", j.kind},
                                         {"stage", "optimizing"},
                                         {"fraction", f},
                                         {"best", info.value("best", json())}});
          },
          &j.cancel);
    } catch (const pipeline::PipelineError& e) {
      throw RpcError(ErrorCode::invalid_params, e.what(), {{"field", params_field(e.field())}});
    }
  });
  return {{"job", job->id}};
}

json Daemon::m_session_read(const json& p, ClientInfo& /*client*/) {
  return store_.read(p["session"], p["file"], p["offset"].get<std::uint64_t>(),
                     p["length"].get<std::size_t>());
}

json Daemon::m_pipeline_refocus(const json& p, ClientInfo& /*client*/) {
  const fs::path dir = store_.path_of(p["session"]);
  if (!fs::exists(dir / "index.tif"))
    throw RpcError(ErrorCode::not_found,
                   "session has no index.tif: run pipeline.run on this sweep session first",
                   {{"field", "params.session"}});
  check_job_bytes("pipeline.refocus", image_read_cost(tiff_shape_or_empty(dir / "index.tif")),
                  cfg_.limits.max_job_bytes, "params.session");
  const cv::Mat index = imageio::read_tiff(dir / "index.tif").front();
  const json meta = read_json_file(dir / "meta.json");
  const int frames = static_cast<int>(meta.value("frames", json::array()).size());
  const int current = p.contains("current") ? p["current"].get<int>() : std::max(0, frames / 2);
  try {
    const auto plan = pipeline::sweep::refocus_plan(index, current, p["x"], p["y"]);
    return {{"target", plan.target_frame}, {"frames", plan.frames}};
  } catch (const pipeline::PipelineError& e) {
    throw RpcError(ErrorCode::invalid_params, e.what(), {{"field", params_field(e.field())}});
  }
}

json Daemon::m_aperture_evaluate(const json& p, ClientInfo& /*client*/) {
  std::vector<optics::AperturePattern> patterns;
  JobCost cost;  // the patterns' float transmittances, counted as each is read (each is bounded)
  for (std::size_t i = 0; i < p["patterns"].size(); ++i) {
    const std::string field = "params.patterns[" + std::to_string(i) + "]";
    patterns.push_back(load_pattern(p["patterns"][i], cfg_, field));
    cost.bytes += patterns.back().transmittance.total() * sizeof(float);
    cost.counts = {{"patterns", i + 1}};
    check_job_bytes("aperture.evaluate", cost, cfg_.limits.max_job_bytes, field);
  }
  try {
    return pipeline::evaluate_apertures(p, patterns);
  } catch (const pipeline::PipelineError& e) {
    throw RpcError(ErrorCode::invalid_params, e.what(), {{"field", params_field(e.field())}});
  }
}

json Daemon::capture_job(Job& job, const CaptureRequest& req) {
  const bool process = req.process && cfg_.run_pipeline_after_capture;
  const auto clear_active_session = [&] {
    std::lock_guard lk(session_m_);
    active_session_.clear();
  };
  CaptureContext ctx{
      cfg_,
      rig_,
      state_,
      store_,
      events_,
      counters_,
      job.id,
      job.cancel,
      [&](double f, const std::string& stage) { jobs_->update(job, f, stage); },
      [&](const std::string& s) {
        jobs_->set_session(job, s);
        std::lock_guard lk(session_m_);
        active_session_ = s;
      },
      [&](const std::string& prompt) {
        events_.publish("warning", {{"job", job.id}, {"code", "waiting_for_user"}, {"message", prompt}});
        std::unique_lock lk(continue_m_);
        continue_flag_ = false;
        continue_cv_.wait(lk, [&] { return continue_flag_ || job.cancel || stopping_; });
        return continue_flag_ && !job.cancel;
      },
      [&](const json& latency) {
        std::lock_guard lk(session_m_);
        last_trigger_latency_ = latency;
      },
      nullptr,
      process,
      nullptr,
      process ? pipeline_params(req.mode, req.preset, json::object()) : json::object()};
  json result;
  try {
    result = run_capture(req, ctx);
  } catch (const CaptureError& e) {
    clear_active_session();
    if (e.kind() == CaptureError::Kind::device_error && e.data().value("kind", "") == "lost") {
      enter_fault(e.data().value("device", "?"), e.what());
    } else if (state_.state() != State::fault) {
      state_.transition(State::idle, e.kind() == CaptureError::Kind::cancelled
                                         ? "aborted"
                                         : std::string("capture failed: ") + e.what());
    }
    throw;  // recorded as the job's error by job_failure
  } catch (...) {
    clear_active_session();
    if (state_.state() != State::fault) state_.transition(State::idle, "capture failed");
    throw;
  }
  clear_active_session();
  if (process) {
    state_.transition(State::processing, req.mode + " pipeline");
    try {
      result["pipeline"] = processing_job(job, req.mode, result["session"], result["path"],
                                          pipeline_params(req.mode, req.preset, json::object()),
                                          std::move(ctx.streamed), ctx.finishing);
      // What the user waits for after the sweep: from the last frame's arrival to the results
      // written (the session finished, the pipeline run, report.json on disk).
      if (const std::int64_t last = result.value("last_frame_monotonic_ns", std::int64_t{0}); last > 0)
        result["pipeline"]["after_last_frame_ms"] =
            static_cast<double>(drivers::monotonic_ns() - last) * 1e-6;
    } catch (const RpcError& e) {
      // The frames stay; the session says failed (or cancelled) and the job fails with the reason.
      state_.transition(State::idle,
                        e.code() == ErrorCode::cancelled ? "processing cancelled" : "processing failed");
      throw;
    } catch (const CaptureError& e) {  // the session finished beside the pipeline could not be
      state_.transition(State::idle, std::string("capture failed: ") + e.what());
      throw;
    }
  }
  state_.transition(State::idle, "capture done");
  return result;
}

// Runs the pipeline on a stored session and keeps its record truthful: a failure marks the
// session `failed` and a cancel `cancelled` (frames kept, the capture's own status saved as
// capture_status); a later successful run gives the capture's status back.
json Daemon::processing_job(Job& job, const std::string& mode, const std::string& id, const std::string& dir,
                            const json& params,
                            std::shared_ptr<pipeline::sweep::StreamingAllInFocus> streamed,
                            std::shared_ptr<CaptureFinishing> finishing) {
  const json meta = finishing ? finishing->meta() : store_.read_meta(id);
  const std::string capture_status = meta.value("capture_status", meta.value("status", "complete"));
  try {
    json report = pipeline_job(job, mode, dir, params, std::move(streamed), finishing ? meta : json());
    // The session's record is touched only once the capture has finished it (throws CaptureError
    // when it could not).
    if (finishing) finishing->wait();
    if (job.cancel) throw RpcError(ErrorCode::cancelled, "processing cancelled", {{"session", id}});
    if (meta.contains("capture_status")) store_.mark(id, capture_status, "", {{"processing", "done"}});
    return report;
  } catch (const RpcError& e) {
    if (finishing) finishing->wait();
    const bool cancelled = job.cancel || e.code() == ErrorCode::cancelled;
    // A bad pipeline parameter is the request's fault, not the session's: its record stays.
    const std::string field = e.data().value("field", "");
    if (!cancelled && field.rfind("params.", 0) == 0) throw;
    try {
      store_.mark(id, cancelled ? "cancelled" : "failed",
                  cancelled ? "processing was cancelled; the frames are kept"
                            : std::string("processing failed: ") + e.what(),
                  {{"capture_status", capture_status}, {"processing", cancelled ? "cancelled" : "failed"}});
    } catch (const std::exception& w) {
      spdlog::warn("session {}: the processing outcome could not be recorded: {}", id, w.what());
    }
    events_.publish("warning", {{"job", job.id},
                                {"code", cancelled ? "processing_cancelled" : "pipeline_failed"},
                                {"message", e.what()},
                                {"session", id}});
    json data = e.data();
    data["session"] = id;
    if (cancelled) throw RpcError(ErrorCode::cancelled, "processing cancelled", data);
    throw RpcError(e.code(), e.what(), data);
  }
}

// The pipeline's parameters with its preset: the request's (`preset`, or params.preset), else the
// rig profile's pipeline.preset, else none (the mode's balanced defaults). A preset the mode does
// not have is refused here, before a job exists.
json Daemon::pipeline_params(const std::string& mode, const std::string& preset, json params) const {
  std::string field = "params.params.preset";
  if (!preset.empty()) {
    field = "params.preset";
    if (params.contains("preset") && params["preset"] != preset)
      throw RpcError(ErrorCode::invalid_params,
                     "params.params.preset: " + params["preset"].dump() + " disagrees with preset \"" +
                         preset + "\": give one",
                     {{"field", "params.params.preset"}});
    params["preset"] = preset;
  } else if (!params.contains("preset")) {
    // The rig profile's preset, where the mode has one of that name (else the mode's defaults).
    const json rp = cfg_.rig.value("pipeline", json::object());
    if (rp.is_object() && rp.contains("preset") && rp["preset"].is_string()) {
      try {
        pipeline::apply_preset(mode, {{"preset", rp["preset"]}});
        params["preset"] = rp["preset"];
      } catch (const pipeline::PipelineError&) {
        spdlog::debug("{} has no preset '{}' (rig.pipeline.preset): its defaults run", mode,
                      rp["preset"].get<std::string>());
      }
    }
  }
  try {
    pipeline::apply_preset(mode, params);
  } catch (const pipeline::PipelineError& e) {
    if (e.field() == "params.preset")
      throw RpcError(ErrorCode::invalid_params, field + ": " + e.what(), {{"field", field}});
    // anything else (a session of no known mode) is named by the run itself
  }
  return params;
}

json Daemon::pipeline_job(Job& job, const std::string& mode, const std::string& session_dir,
                          const json& params, std::shared_ptr<pipeline::sweep::StreamingAllInFocus> streamed,
                          json session_meta) {
  pipeline::RunContext ctx;
  ctx.streamed = std::move(streamed);
  ctx.session_meta = std::move(session_meta);
  ctx.session_dir = session_dir;
  ctx.params = params;
  ctx.cancel = &job.cancel;
  ctx.progress = [&](double f, const std::string& stage) {
    jobs_->update(job, f, stage);
    events_.publish("progress", {{"job", job.id}, {"kind", job.kind}, {"stage", stage}, {"fraction", f}});
  };
  try {
    json report = pipeline::run_session(mode, ctx);
    counters_.processed += 1;
    return report;
  } catch (const pipeline::Cancelled& e) {  // nothing was written
    throw RpcError(ErrorCode::cancelled, e.what(), {{"field", "cancel"}});
  } catch (const pipeline::PipelineError& e) {
    throw RpcError(ErrorCode::pipeline_error, e.what(), {{"field", e.field()}});
  } catch (const RpcError&) {
    throw;
  } catch (const std::exception& e) {
    throw RpcError(ErrorCode::pipeline_error, e.what(), {{"field", "session"}});
  }
}

}  // namespace psfcam::daemon
