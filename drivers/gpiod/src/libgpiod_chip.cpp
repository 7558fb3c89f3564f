// The libgpiod 1.6 implementation of the GpioChip seam.
#include <gpiod.h>

#include <cerrno>
#include <map>
#include <system_error>

#include "psfcam/drivers/gpiod/gpiod_trigger.hpp"

namespace psfcam::drivers::gpiod {
namespace {

[[noreturn]] void fail(const std::string& what) {
  throw std::system_error(errno, std::generic_category(), what);
}

class LibgpiodChip final : public GpioChip {
 public:
  ~LibgpiodChip() override { close(); }
  void open(const std::string& chip) override {
    close();
    chip_ = gpiod_chip_open_lookup(chip.c_str());
    if (!chip_) fail("opening GPIO chip '" + chip + "'");
    name_ = chip;
  }
  void close() override {
    for (auto& [offset, line] : lines_) gpiod_line_release(line);
    lines_.clear();
    if (chip_) gpiod_chip_close(chip_);
    chip_ = nullptr;
  }
  std::string label() const override {
    if (!chip_) return name_;
    return std::string(gpiod_chip_name(chip_)) + " (" + gpiod_chip_label(chip_) + ", " +
           std::to_string(gpiod_chip_num_lines(chip_)) + " lines)";
  }
  void request_output(unsigned offset, const std::string& consumer, bool active_low) override {
    gpiod_line* line = get(offset);
    if (gpiod_line_request_output_flags(line, consumer.c_str(),
                                        active_low ? GPIOD_LINE_REQUEST_FLAG_ACTIVE_LOW : 0, 0) != 0)
      fail("requesting line " + std::to_string(offset) + " as output");
    lines_[offset] = line;
  }
  void request_edges(unsigned offset, const std::string& consumer, bool active_low) override {
    gpiod_line* line = get(offset);
    if (gpiod_line_request_both_edges_events_flags(line, consumer.c_str(),
                                                   active_low ? GPIOD_LINE_REQUEST_FLAG_ACTIVE_LOW : 0) != 0)
      fail("requesting edge events on line " + std::to_string(offset));
    lines_[offset] = line;
  }
  void set_value(unsigned offset, bool active) override {
    if (gpiod_line_set_value(requested(offset), active ? 1 : 0) != 0)
      fail("setting line " + std::to_string(offset));
  }
  std::optional<GpioEdge> wait_edge(unsigned offset, std::chrono::nanoseconds timeout) override {
    gpiod_line* line = requested(offset);
    timespec ts{static_cast<time_t>(timeout.count() / 1'000'000'000),
                static_cast<long>(timeout.count() % 1'000'000'000)};
    const int rc = gpiod_line_event_wait(line, &ts);
    if (rc < 0) fail("waiting for an edge on line " + std::to_string(offset));
    if (rc == 0) return std::nullopt;
    gpiod_line_event ev{};
    if (gpiod_line_event_read(line, &ev) != 0) fail("reading an edge on line " + std::to_string(offset));
    return GpioEdge{ev.event_type == GPIOD_LINE_EVENT_RISING_EDGE,
                    static_cast<std::int64_t>(ev.ts.tv_sec) * 1'000'000'000 + ev.ts.tv_nsec};
  }

 private:
  gpiod_line* get(unsigned offset) {
    if (!chip_) {
      errno = ENODEV;
      fail("GPIO chip not open");
    }
    gpiod_line* line = gpiod_chip_get_line(chip_, offset);
    if (!line) fail("line " + std::to_string(offset) + " of " + name_);
    return line;
  }
  gpiod_line* requested(unsigned offset) {
    const auto it = lines_.find(offset);
    if (it == lines_.end()) {
      errno = EINVAL;
      fail("line " + std::to_string(offset) + " was not requested");
    }
    return it->second;
  }

  gpiod_chip* chip_ = nullptr;
  std::string name_;
  std::map<unsigned, gpiod_line*> lines_;
};

}  // namespace

std::unique_ptr<GpioChip> make_libgpiod_chip() { return std::make_unique<LibgpiodChip>(); }

}  // namespace psfcam::drivers::gpiod
