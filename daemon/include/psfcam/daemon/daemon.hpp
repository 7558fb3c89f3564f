#pragma once
// psfcamd: owns the rig's devices, the state machine, the job lanes, the session store and the
// event bus; answers JSON-RPC requests (handle()) — the Server only moves bytes.

#include <atomic>
#include <condition_variable>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <nlohmann/json.hpp>
#include <string>
#include <thread>

#include "psfcam/config/config.hpp"
#include "psfcam/daemon/errors.hpp"
#include "psfcam/daemon/events.hpp"
#include "psfcam/daemon/jobs.hpp"
#include "psfcam/daemon/request_pool.hpp"
#include "psfcam/daemon/sequencer.hpp"
#include "psfcam/daemon/session_store.hpp"
#include "psfcam/daemon/state_machine.hpp"
#include "psfcam/drivers/factory.hpp"
#include "psfcam/proto/protocol.hpp"

namespace psfcam::daemon {

// The wire's error for a capture error: the kind's code (invalid_params, limit_exceeded, not_found,
// busy, invalid_state, device_error, io_error, cancelled: the code of the same name), the message,
// and the error's data with data.field set to its field when it names one. The one place a
// CaptureError becomes an RpcError, for request replies and job records alike.
proto::RpcError to_rpc_error(const CaptureError& e);
// A failed job's record {code, message, data}: a CaptureError through to_rpc_error, an RpcError as
// it is, anything else internal_error with the exception's message. Cancelled for the code
// cancelled.
JobFailure job_failure(const std::exception& e);

// What the daemon knows about the connection a request came on.
struct ClientInfo {
  std::uint64_t id = 0;
  bool tcp = false;
  bool authenticated = true;  // TCP connections start unauthenticated
  bool read_only = false;     // the viewer's WebSocket before system.hello with the token
  int failed_auth = 0;        // system.hello calls with a wrong token (the server backs off and closes)
  std::string name;
  EventBus::Sink sink;  // where this connection's notifications go
};

class Daemon {
 public:
  explicit Daemon(config::DaemonConfig cfg);
  ~Daemon();

  // Opens the devices (a missing device starts the daemon in fault, not a crash), recovers sessions
  // cut off by a crash, parks the actuator.
  void start();
  // Stops jobs (aborting a capture, flushing its session), parks the actuator, closes devices.
  void stop();

  // One request line in, one response line out ("" for JSON-RPC notifications).
  std::string handle(const std::string& line, ClientInfo& client);
  // The same, the response handed to `reply` exactly once: before handle returns, or later from
  // a request-pool thread for the methods that read client-named files (runs_on_pool). `client`
  // is read only before handle returns.
  using Reply = std::function<void(std::string)>;
  void handle(const std::string& line, ClientInfo& client, Reply reply);
  static bool runs_on_pool(const std::string& method);
  // The method table: every method's handler, and whether it runs on the request pool.
  struct Method {
    nlohmann::json (Daemon::*handler)(const nlohmann::json& params, ClientInfo& client);
    bool on_pool = false;
  };
  static const std::map<std::string, Method>& methods();
  void client_disconnected(const ClientInfo& client);

  // Set by system.shutdown (and SIGTERM through request_shutdown).
  void set_shutdown_handler(std::function<void()> h) { on_shutdown_ = std::move(h); }
  void request_shutdown(const std::string& why);

  // Seconds since the device monitor last finished a round (it asks every device whether it is
  // connected every 250 ms): a hung device stops the rounds, and main stops the systemd watchdog.
  double monitor_age_s() const;

  const config::DaemonConfig& config() const { return cfg_; }
  Counters& counters() { return counters_; }
  EventBus& events() { return events_; }
  StateMachine& state() { return state_; }
  // Connected clients, as the server's connection gate counts them (set from the io threads).
  std::size_t clients() const { return clients_.load(); }
  void set_clients(std::size_t n) { clients_.store(n); }

 private:
  nlohmann::json dispatch(const std::string& method, const nlohmann::json& params, ClientInfo& client);
  // One handler per method of methods.json (daemon.cpp's table).
  nlohmann::json m_system_hello(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_system_status(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_system_shutdown(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_device_list(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_device_describe(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_device_get(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_device_set(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_capture_plan(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_capture_start(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_capture_abort(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_capture_continue(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_job_status(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_job_list(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_job_cancel(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_events_subscribe(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_session_list(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_session_describe(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_session_delete(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_pipeline_run(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_aperture_upload(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_aperture_select(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_aperture_optimize(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_session_read(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_pipeline_refocus(const nlohmann::json& params, ClientInfo& client);
  nlohmann::json m_aperture_evaluate(const nlohmann::json& params, ClientInfo& client);
  std::string answer(const proto::Request& req, const std::function<nlohmann::json()>& work);
  nlohmann::json status();
  void check_pipeline_cost(const std::string& mode, const std::filesystem::path& dir,
                           const nlohmann::json& params) const;
  nlohmann::json capabilities() const;
  drivers::Device* device(const std::string& name);
  std::vector<drivers::Device*> devices();
  nlohmann::json capture_job(Job& job, const struct CaptureRequest& req);
  nlohmann::json processing_job(Job& job, const std::string& mode, const std::string& session,
                                const std::string& session_dir, const nlohmann::json& params,
                                std::shared_ptr<pipeline::sweep::StreamingAllInFocus> streamed,
                                std::shared_ptr<CaptureFinishing> finishing = nullptr);
  nlohmann::json pipeline_params(const std::string& mode, const std::string& preset,
                                 nlohmann::json params) const;
  nlohmann::json pipeline_job(Job& job, const std::string& mode, const std::string& session_dir,
                              const nlohmann::json& params,
                              std::shared_ptr<pipeline::sweep::StreamingAllInFocus> streamed = nullptr,
                              nlohmann::json session_meta = nullptr);
  void enter_fault(const std::string& device, const std::string& reason);
  void refuse_during_capture(const std::string& method) const;
  void monitor_devices();
  void on_state(State from, State to, const std::string& reason);

  config::DaemonConfig cfg_;
  drivers::Rig rig_;
  StateMachine state_;
  SessionStore store_;
  EventBus events_;
  Counters counters_;
  std::unique_ptr<Jobs> jobs_;
  RequestPool pool_{2};
  // Held by every request that commands a device (device.set, aperture.upload/select) across its
  // "no capture is queued or running" check and the command, and by capture.start across its
  // checks and the job's submission: a capture owns the devices from its submission to its end,
  // and no client command reaches them meanwhile. Never held across a capture or by the monitor.
  std::mutex device_m_;
  std::string active_session_;
  std::string fault_device_;
  std::mutex continue_m_;
  std::condition_variable continue_cv_;
  bool continue_flag_ = false;
  std::thread monitor_;
  std::atomic<std::int64_t> monitor_beat_ns_{0};  // steady clock
  std::atomic<bool> stopping_{false};
  std::function<void()> on_shutdown_;
  double started_s_ = 0;
  std::atomic<std::size_t> clients_{0};
  std::mutex session_m_;
  nlohmann::json last_trigger_latency_;  // from the last capture's probe (guarded by session_m_)
};

}  // namespace psfcam::daemon
