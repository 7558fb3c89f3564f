// Mock diffuser: motorised (moves and settles in settle_ms) or manual (the user confirms).
#include <chrono>
#include <mutex>
#include <thread>

#include "mock_common.hpp"
#include "psfcam/drivers/mock/mock.hpp"
#include "psfcam/optics/diffuser.hpp"

namespace psfcam::drivers::mock {

class MockDiffuser final : public Diffuser {
 public:
  MockDiffuser(const std::string& name, const nlohmann::json& cfg) : Diffuser(name) {
    info_.motorised = cfg.value("motorised", false);
    info_.settle_ms = cfg.value("settle_ms", 200.0);
    info_.profile = cfg.value("profile", std::string("gaussian"));
    info_.angle_deg = cfg.value("angle_deg", 20.0);
    // Vendors rate Gaussian diffusers by FWHM; the device reports θ as the standard deviation.
    if (cfg.contains("fwhm_deg")) {
      if (info_.profile != "gaussian")
        throw DeviceError(ErrorKind::invalid_setting, name,
                          "fwhm_deg is only defined for a gaussian diffuser", "fwhm_deg");
      info_.angle_deg = cfg.value("fwhm_deg", 0.0) / optics::kGaussianFwhmPerStd;
    }
  }
  std::string backend() const override { return "mock"; }
  nlohmann::json describe() const override {
    std::lock_guard lk(m_);
    return {{"backend", "mock"},
            {"model", info_.motorised ? "simulated motorised diffuser" : "simulated hand-placed diffuser"},
            {"kind", kind()},
            {"capabilities", info_.motorised ? nlohmann::json{"insert", "remove"} : nlohmann::json{"manual"}},
            {"limits",
             {{"settle_ms", info_.settle_ms}, {"profile", info_.profile}, {"angle_deg", info_.angle_deg}}},
            {"counters", {{"moves", moves_}}},
            {"connected", connected_}};
  }
  nlohmann::json get() const override {
    std::lock_guard lk(m_);
    return {{"inserted", target_}};
  }
  void set(const nlohmann::json& s) override {
    reject_unknown(name(), s, {"inserted"});
    if (s.contains("inserted")) {
      if (!s["inserted"].is_boolean())
        throw DeviceError(ErrorKind::invalid_setting, name(), "inserted: expected true or false", "inserted");
      if (info_.motorised)
        set_inserted(s["inserted"].get<bool>());
      else
        confirm_manual(s["inserted"].get<bool>());
    }
  }
  void connect() override {
    std::lock_guard lk(m_);
    connected_ = true;
  }
  void disconnect() override {
    std::lock_guard lk(m_);
    connected_ = false;
  }
  bool connected() const override {
    std::lock_guard lk(m_);
    return connected_;
  }
  DiffuserInfo info() const override { return info_; }

  void set_inserted(bool inserted) override {
    if (!info_.motorised)
      throw DeviceError(ErrorKind::unsupported, name(),
                        "this diffuser is moved by hand (no motor in the rig profile)");
    std::lock_guard lk(m_);
    require_connected(name(), connected_);
    if (inserted == target_) return;
    target_ = inserted;
    settled_ns_ = monotonic_ns() + static_cast<std::int64_t>(info_.settle_ms * 1e6);
    ++moves_;
  }
  void wait_settled(std::chrono::milliseconds timeout) override {
    std::int64_t settled;
    {
      std::lock_guard lk(m_);
      settled = settled_ns_;
    }
    const std::int64_t wait = settled - monotonic_ns();
    if (wait > timeout.count() * 1'000'000)
      throw DeviceError(ErrorKind::timeout, name(), "diffuser did not settle in time");
    if (wait > 0) std::this_thread::sleep_for(std::chrono::nanoseconds(wait));
  }
  bool inserted() const override {
    std::lock_guard lk(m_);
    return target_;
  }
  void confirm_manual(bool inserted) override {
    std::lock_guard lk(m_);
    target_ = inserted;
    settled_ns_ = monotonic_ns();
  }
  bool in_at(std::int64_t t_ns) const {
    std::lock_guard lk(m_);
    // While moving, the old state counts until settled.
    return t_ns >= settled_ns_ ? target_ : !target_;
  }

 private:
  mutable std::mutex m_;
  DiffuserInfo info_;
  bool target_ = false;
  std::int64_t settled_ns_ = 0;
  bool connected_ = true;
  std::uint64_t moves_ = 0;
};

std::unique_ptr<Diffuser> make_diffuser(const std::string& name, const nlohmann::json& cfg) {
  return std::make_unique<MockDiffuser>(name, cfg);
}
bool diffuser_in_at(const MockDiffuser& diffuser, std::int64_t t_ns) { return diffuser.in_at(t_ns); }
MockDiffuser* as_mock(Diffuser* device) { return dynamic_cast<MockDiffuser*>(device); }

}  // namespace psfcam::drivers::mock
