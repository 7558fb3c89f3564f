#include "psfcam/config/config.hpp"

#include <arpa/inet.h>

#include <algorithm>
#include <fstream>
#include <sstream>

#include "psfcam/proto/schema.hpp"

namespace psfcam::config {

extern const std::string_view kDaemonSchemaJson;
extern const std::string_view kRigSchemaJson;

namespace fs = std::filesystem;

const nlohmann::json& daemon_schema() {
  static const nlohmann::json s = nlohmann::json::parse(kDaemonSchemaJson);
  return s;
}
const nlohmann::json& rig_schema() {
  static const nlohmann::json s = nlohmann::json::parse(kRigSchemaJson);
  return s;
}

namespace {

std::string read_file(const fs::path& file) {
  std::error_code ec;
  const fs::file_status st = fs::status(file, ec);
  if (st.type() == fs::file_type::not_found) throw ConfigError(file.string(), "", "no such file");
  // A name too long, a loop of links, a folder without permission: the system's own words.
  if (ec) throw ConfigError(file.string(), "", "cannot be read: " + ec.message());
  if (fs::is_directory(st)) throw ConfigError(file.string(), "", "is a folder, expected a JSON file");
  // A device or a pipe (/dev/zero, a FIFO) would be read without end or wait for a writer.
  if (!fs::is_regular_file(st)) throw ConfigError(file.string(), "", "is not a regular file");
  const auto size = fs::file_size(file, ec);
  if (!ec && size > (16u << 20))
    throw ConfigError(file.string(), "", "larger than 16 MiB; not a config file");
  std::ifstream in(file, std::ios::binary);
  if (!in) throw ConfigError(file.string(), "", "cannot be read (permissions?)");
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

nlohmann::json parse_json(const std::string& text, const std::string& file) {
  try {
    return nlohmann::json::parse(text);
  } catch (const nlohmann::json::parse_error& e) {
    // e.byte is the offset of the problem; give line and column, which a person can find.
    std::size_t line = 1, col = 1;
    for (std::size_t i = 0; i + 1 < e.byte && i < text.size(); ++i) {
      if (text[i] == '\n') {
        ++line;
        col = 1;
      } else {
        ++col;
      }
    }
    throw ConfigError(file, "",
                      "invalid JSON at line " + std::to_string(line) + ", column " + std::to_string(col));
  } catch (const nlohmann::json::exception& e) {
    // Well-formed text the parser still refuses, e.g. a number too large for a double.
    throw ConfigError(file, "", std::string("invalid JSON: ") + e.what());
  }
}

void check(const nlohmann::json& schema, const nlohmann::json& v, const std::string& file,
           const std::string& root = "") {
  if (auto bad = proto::validate(schema, v, root)) throw ConfigError(file, bad->path, bad->message);
}

unsigned parse_mode(const std::string& s) { return static_cast<unsigned>(std::stoul(s, nullptr, 8)); }

}  // namespace

std::pair<std::string, unsigned short> parse_host_port(const std::string& s, const std::string& field) {
  const auto colon = s.rfind(':');
  if (colon == std::string::npos || colon == 0 || colon + 1 == s.size())
    throw ConfigError("", field, "expected HOST:PORT, got '" + s + "'");
  std::string host = s.substr(0, colon);
  if (host.size() > 2 && host.front() == '[' && host.back() == ']') host = host.substr(1, host.size() - 2);
  const std::string port = s.substr(colon + 1);
  unsigned long p = 0;
  try {
    std::size_t used = 0;
    p = std::stoul(port, &used);
    if (used != port.size()) throw std::invalid_argument("trailing");
  } catch (const std::exception&) {
    throw ConfigError("", field, "port '" + port + "' is not a number");
  }
  if (p == 0 || p > 65535) throw ConfigError("", field, "port must be in 1..65535");
  return {host, static_cast<unsigned short>(p)};
}

namespace {

// obj[key] as a number (`fallback` where it is absent); anything else is a ConfigError naming
// `field`. The schema leaves some device fields to their backend, so they are checked here.
double number_at(const nlohmann::json& obj, const char* key, double fallback, const std::string& file,
                 const std::string& field) {
  if (!obj.is_object() || !obj.contains(key)) return fallback;
  const nlohmann::json& v = obj[key];
  if (!v.is_number()) throw ConfigError(file, field, std::string("must be a number, got ") + v.type_name());
  return v.get<double>();
}

}  // namespace

nlohmann::json validate_rig(const nlohmann::json& rig, const std::string& file) {
  check(rig_schema(), rig, file);
  nlohmann::json out = proto::apply_defaults(rig_schema(), rig);
  if (out.contains("focus") && !out["devices"].contains("focus"))
    throw ConfigError(file, "devices.focus", "the profile has a focus section but no focus actuator device");
  const auto& optics = out["optics"];
  if (out.contains("focus")) {
    // Somewhere in its travel the actuator must put the sensor behind the focal length, or no
    // object distance can be in focus.
    const auto& focus = out["focus"];
    const nlohmann::json dev = out["devices"].value("focus", nlohmann::json::object());
    const double at_zero =
        number_at(focus, "lens_sensor_mm_at_zero", 0.0, file, "focus.lens_sensor_mm_at_zero");
    const double per_unit = number_at(focus, "mm_per_unit", 1.0, file, "focus.mm_per_unit");
    const double a = number_at(dev, "min_mm", 0.0, file, "devices.focus.min_mm");
    const double b = number_at(dev, "max_mm", 1.0, file, "devices.focus.max_mm");
    const double u_max = std::max(at_zero + per_unit * a, at_zero + per_unit * b);
    if (u_max <= number_at(optics, "focal_length_mm", 0.0, file, "optics.focal_length_mm"))
      throw ConfigError(
          file, "focus.lens_sensor_mm_at_zero",
          "over the actuator's whole travel the lens-sensor distance stays within the focal length (" +
              optics["focal_length_mm"].dump() + " mm): nothing can be in focus");
  }
  if (out.contains("sensor") && out["sensor"].contains("noise_calibration")) {
    const auto& cal = out["sensor"]["noise_calibration"];
    for (std::size_t i = 1; i < cal.size(); ++i)
      if (cal[i]["gain_db"].get<double>() <= cal[i - 1]["gain_db"].get<double>())
        throw ConfigError(file, "sensor.noise_calibration[" + std::to_string(i) + "].gain_db",
                          "entries must be sorted by increasing gain");
  }
  return out;
}

nlohmann::json load_rig(const fs::path& file) {
  return validate_rig(parse_json(read_file(file), file.string()), file.string());
}

DaemonConfig parse_daemon_config(const std::string& text, const fs::path& file) {
  const std::string fname = file.string();
  nlohmann::json j = parse_json(text, fname);
  check(daemon_schema(), j, fname);
  j = proto::apply_defaults(daemon_schema(), j);
  DaemonConfig c;
  c.source = file;
  c.socket = j["socket"];
  c.socket_mode = parse_mode(j["socket_mode"]);
  c.data_dir = j["data_dir"].get<std::string>();
  c.log_level = j["log_level"];
  const auto& l = j["limits"];
  c.limits.max_message_bytes = l["max_message_bytes"];
  c.limits.max_clients = l["max_clients"];
  c.limits.max_queued_jobs = l["max_queued_jobs"];
  c.limits.max_frames_per_stack = l["max_frames_per_stack"];
  c.limits.min_free_disk_mb = l["min_free_disk_mb"];
  c.limits.max_pending_events = l["max_pending_events"];
  c.limits.max_job_bytes = l["max_job_bytes"];
  c.limits.max_depth = l["max_depth"];
  c.limits.max_keys = l["max_keys"];
  c.limits.max_array_length = l["max_array_length"];
  c.limits.max_string_bytes = l["max_string_bytes"];
  c.limits.max_client_queue_bytes = l["max_client_queue_bytes"];
  c.limits.request_timeout_s = l["request_timeout_s"];
  c.limits.idle_timeout_s = l["idle_timeout_s"];
  c.tcp_enabled = j["tcp"]["enabled"];
  c.tcp_listen = j["tcp"]["listen"];
  c.tcp_token = j["tcp"]["token"];
  const auto& t = j["tcp"];
  c.tcp_limits.max_clients = t["max_clients"];
  c.tcp_limits.max_unauthenticated = std::min(t["max_unauthenticated"].get<int>(), c.tcp_limits.max_clients);
  c.tcp_limits.auth_timeout_s = t["auth_timeout_s"];
  c.tcp_limits.auth_backoff_ms = t["auth_backoff_ms"];
  c.tcp_limits.max_failed_auth = t["max_failed_auth"];
  c.tcp_limits.auth_lockout_s = t["auth_lockout_s"];
  if (c.tcp_enabled) {
    parse_host_port(c.tcp_listen, "tcp.listen");
    if (c.tcp_token.size() < 16)
      throw ConfigError(fname, "tcp.token",
                        "TCP is enabled, so a token of at least 16 characters is required");
  }
  c.http_enabled = j["http"]["enabled"];
  c.http_listen = j["http"]["listen"];
  if (c.http_enabled) check_http_listen(c, "http.listen", fname);
  c.run_pipeline_after_capture = j["pipeline"]["run_after_capture"];
  c.pipeline_threads = j["pipeline"]["threads"];
  const fs::path base = file.empty() ? fs::current_path() : file.parent_path();
  if (const std::string charts = j["http"]["charts_dir"]; !charts.empty()) {
    const fs::path dir = charts;
    c.http_charts_dir = dir.is_absolute() ? dir : base / dir;
    std::error_code ec;
    if (c.http_enabled && !fs::is_directory(c.http_charts_dir, ec))
      throw ConfigError(fname, "http.charts_dir", c.http_charts_dir.string() + " is not a folder");
  }
  if (j.contains("aperture_bank")) {
    fs::path bank = j["aperture_bank"].get<std::string>();
    c.aperture_bank = bank.is_absolute() ? bank : base / bank;
  }
  if (j["rig"].is_object()) {
    c.rig = validate_rig(j["rig"], fname + " (rig)");
  } else {
    fs::path rig = j["rig"].get<std::string>();
    if (!rig.is_absolute()) rig = base / rig;
    try {
      c.rig = load_rig(rig);
    } catch (const ConfigError& e) {
      std::error_code ec;
      if (fs::status(rig, ec).type() == fs::file_type::not_found)
        throw ConfigError(fname, "rig", "rig profile " + rig.string() + " does not exist");
      if (ec)
        throw ConfigError(fname, "rig", "rig profile " + rig.string() + " cannot be read: " + ec.message());
      throw;
    }
    c.rig_source = rig;
  }
  return c;
}

void check_http_listen(const DaemonConfig& c, const std::string& field, const std::string& file) {
  std::string host;
  try {
    host = parse_host_port(c.http_listen, field).first;
  } catch (const ConfigError& e) {
    const std::string what = e.what(), prefix = field + ": ";
    throw ConfigError(file, field, what.rfind(prefix, 0) == 0 ? what.substr(prefix.size()) : what);
  }
  unsigned char addr[16] = {};
  bool loopback = false;
  if (::inet_pton(AF_INET, host.c_str(), addr) == 1) {
    loopback = addr[0] == 127;
  } else if (::inet_pton(AF_INET6, host.c_str(), addr) == 1) {
    static const unsigned char one[16] = {0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1};
    loopback = std::equal(addr, addr + 16, one);
  } else {
    throw ConfigError(file, field, "'" + host + "' is not an IP address");
  }
  if (!loopback && c.tcp_token.size() < 16)
    throw ConfigError(file, field,
                      "'" + host +
                          "' is beyond the loopback: set tcp.token (at least 16 characters), which every "
                          "state-changing method from the viewer then needs");
}

DaemonConfig load_daemon_config(const fs::path& file) { return parse_daemon_config(read_file(file), file); }

}  // namespace psfcam::config
