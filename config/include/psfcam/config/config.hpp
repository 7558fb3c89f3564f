#pragma once
// The daemon config and rig profiles: loading, schema validation (config/schema/*.json, embedded),
// defaults. Every error names the offending field path and what was expected.

#include <cstdint>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <stdexcept>
#include <string>

namespace psfcam::config {

class ConfigError : public std::runtime_error {
 public:
  ConfigError(std::string file, std::string field, const std::string& message)
      : std::runtime_error((file.empty() ? "" : file + ": ") + (field.empty() ? "" : field + ": ") + message),
        file_(std::move(file)),
        field_(std::move(field)) {}
  const std::string& file() const { return file_; }
  const std::string& field() const { return field_; }

 private:
  std::string file_;
  std::string field_;
};

struct Limits {
  std::size_t max_message_bytes = 1 << 20;
  int max_clients = 64;
  int max_queued_jobs = 8;
  int max_frames_per_stack = 400;
  double min_free_disk_mb = 256;
  std::size_t max_pending_events = 4096;  // events queued per connection before events are dropped
  // Memory pipeline.run, pipeline.refocus and aperture.evaluate may build (estimated before any
  // pixel is read): a 400-frame 1280 x 1024 sweep needs about 5.3 GB.
  std::uint64_t max_job_bytes = 6ull << 30;
  // Request parsing (proto::ParseLimits).
  int max_depth = 64;
  std::size_t max_keys = 10000;
  std::size_t max_array_length = 100000;
  std::size_t max_string_bytes = 65536;
  // Per connection.
  // Replies + events queued; past it the connection is closed.
  std::size_t max_client_queue_bytes = 16u << 20;
  double request_timeout_s = 30;  // from a request's first byte to its newline
  double idle_timeout_s = 900;    // no bytes either way; 0 = never
};

// TCP connections (the Unix socket is limited by Limits::max_clients alone).
struct TcpLimits {
  int max_clients = 16;         // authenticated or not
  int max_unauthenticated = 4;  // not yet past system.hello
  double auth_timeout_s = 5;
  double auth_backoff_ms = 100;  // refusal after the n-th failed token: backoff * 2^(n-1), at most 60 s
  int max_failed_auth = 10;      // per address, then locked out for auth_lockout_s
  double auth_lockout_s = 600;
};

struct DaemonConfig {
  std::filesystem::path source;  // the file it came from (empty for built-in defaults)
  std::string socket = "/run/psfcamd/psfcamd.sock";
  unsigned socket_mode = 0660;
  std::filesystem::path data_dir = "/var/lib/psfcamd";
  std::filesystem::path aperture_bank;  // empty = none configured
  std::string log_level = "info";
  Limits limits;
  bool tcp_enabled = false;
  std::string tcp_listen = "127.0.0.1:7878";
  std::string tcp_token;
  bool http_enabled = false;  // the browser viewer (docs/viewer.md)
  std::string http_listen = "127.0.0.1:8080";
  std::filesystem::path http_charts_dir;  // the viewer's reference charts; empty = the default folder
  TcpLimits tcp_limits;
  bool run_pipeline_after_capture = true;
  int pipeline_threads = 2;
  nlohmann::json rig;  // the validated rig profile, with defaults applied
  std::filesystem::path rig_source;
};

const nlohmann::json& daemon_schema();
const nlohmann::json& rig_schema();

// Parse + validate the daemon config; loads the rig profile it names. Throws ConfigError.
DaemonConfig load_daemon_config(const std::filesystem::path& file);
DaemonConfig parse_daemon_config(const std::string& text, const std::filesystem::path& file_for_errors = {});
// Validate a rig profile (throws ConfigError) and return it with defaults applied.
nlohmann::json validate_rig(const nlohmann::json& rig, const std::string& file_for_errors = {});
nlohmann::json load_rig(const std::filesystem::path& file);

// Checks http.listen (given as `field`): an IP address and port; a bind beyond the loopback needs
// tcp.token (at least 16 characters), which state-changing methods then require. Throws ConfigError.
void check_http_listen(const DaemonConfig& c, const std::string& field, const std::string& file = {});

// Parse "HOST:PORT" (throws ConfigError naming `field`).
std::pair<std::string, unsigned short> parse_host_port(const std::string& s, const std::string& field);

}  // namespace psfcam::config
