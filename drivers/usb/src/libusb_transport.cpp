// libusb-1.0 bulk transport for the rig controller, with hot-plug callbacks serviced on a small
// event thread (libusb only calls them from inside libusb_handle_events).
#include <libusb.h>

#include <atomic>
#include <mutex>
#include <thread>

#include "psfcam/drivers/usb/rig_controller.hpp"

namespace psfcam::drivers::usb {
namespace {

constexpr unsigned char kOutEndpoint = 0x01, kInEndpoint = 0x81;
constexpr int kInterface = 0;

ErrorKind kind_of(int rc) {
  switch (rc) {
    case LIBUSB_ERROR_NO_DEVICE:
    case LIBUSB_ERROR_NOT_FOUND:
    case LIBUSB_ERROR_PIPE:
      return ErrorKind::lost;
    case LIBUSB_ERROR_TIMEOUT:
      return ErrorKind::timeout;
    case LIBUSB_ERROR_BUSY:
      return ErrorKind::busy;
    case LIBUSB_ERROR_ACCESS:
      return ErrorKind::not_connected;
    default:
      return ErrorKind::io;
  }
}

class LibusbTransport final : public UsbTransport {
 public:
  explicit LibusbTransport(UsbIdentity id) : id_(std::move(id)) {
    if (libusb_init(&ctx_) != 0) {
      ctx_ = nullptr;
      return;
    }
    if (libusb_has_capability(LIBUSB_CAP_HAS_HOTPLUG)) {
      libusb_hotplug_register_callback(ctx_,
                                       static_cast<libusb_hotplug_event>(LIBUSB_HOTPLUG_EVENT_DEVICE_ARRIVED |
                                                                         LIBUSB_HOTPLUG_EVENT_DEVICE_LEFT),
                                       LIBUSB_HOTPLUG_NO_FLAGS, id_.vendor_id, id_.product_id,
                                       LIBUSB_HOTPLUG_MATCH_ANY, &LibusbTransport::on_hotplug, this,
                                       &hotplug_handle_);
      running_ = true;
      events_ = std::thread([this] {
        while (running_) {
          timeval tv{0, 100'000};
          libusb_handle_events_timeout_completed(ctx_, &tv, nullptr);
        }
      });
    }
  }
  ~LibusbTransport() override {
    close();
    if (ctx_ && hotplug_handle_) libusb_hotplug_deregister_callback(ctx_, hotplug_handle_);
    running_ = false;
    if (events_.joinable()) events_.join();
    if (ctx_) libusb_exit(ctx_);
  }

  void open() override {
    close();
    if (!ctx_) throw TransportError(ErrorKind::unsupported, "libusb could not be initialised");
    libusb_device** list = nullptr;
    const ssize_t n = libusb_get_device_list(ctx_, &list);
    if (n < 0)
      throw TransportError(ErrorKind::io,
                           std::string("listing USB devices: ") + libusb_strerror(static_cast<int>(n)));
    libusb_device_handle* found = nullptr;
    int last_rc = LIBUSB_ERROR_NOT_FOUND;
    for (ssize_t i = 0; i < n && !found; ++i) {
      libusb_device_descriptor d{};
      if (libusb_get_device_descriptor(list[i], &d) != 0 || d.idVendor != id_.vendor_id ||
          d.idProduct != id_.product_id)
        continue;
      libusb_device_handle* h = nullptr;
      last_rc = libusb_open(list[i], &h);
      if (last_rc != 0) continue;
      if (!id_.serial.empty()) {
        unsigned char serial[128] = {};
        if (d.iSerialNumber == 0 ||
            libusb_get_string_descriptor_ascii(h, d.iSerialNumber, serial, sizeof serial) < 0 ||
            id_.serial != reinterpret_cast<char*>(serial)) {
          libusb_close(h);
          last_rc = LIBUSB_ERROR_NOT_FOUND;
          continue;
        }
      }
      found = h;
    }
    libusb_free_device_list(list, 1);
    if (!found)
      throw TransportError(
          kind_of(last_rc) == ErrorKind::not_connected ? ErrorKind::not_connected : ErrorKind::lost,
          "no board " + id_.key() + " (" + libusb_strerror(last_rc) +
              (last_rc == LIBUSB_ERROR_ACCESS ? "; check the udev rule and group psfcam" : "") + ")");
    libusb_set_auto_detach_kernel_driver(found, 1);
    const int rc = libusb_claim_interface(found, kInterface);
    if (rc != 0) {
      libusb_close(found);
      throw TransportError(kind_of(rc), std::string("claiming interface 0: ") + libusb_strerror(rc));
    }
    std::lock_guard lk(m_);
    handle_ = found;
  }
  void close() override {
    std::lock_guard lk(m_);
    if (!handle_) return;
    libusb_release_interface(handle_, kInterface);
    libusb_close(handle_);
    handle_ = nullptr;
  }
  bool is_open() const override {
    std::lock_guard lk(m_);
    return handle_ != nullptr;
  }
  void write(const std::vector<std::uint8_t>& bytes, std::chrono::milliseconds timeout) override {
    int done = 0;
    const int rc =
        libusb_bulk_transfer(require(), kOutEndpoint, const_cast<unsigned char*>(bytes.data()),
                             static_cast<int>(bytes.size()), &done, static_cast<unsigned>(timeout.count()));
    if (rc != 0) throw TransportError(kind_of(rc), std::string("bulk OUT: ") + libusb_strerror(rc));
    if (done != static_cast<int>(bytes.size())) throw TransportError(ErrorKind::io, "bulk OUT: short write");
  }
  std::size_t read(std::uint8_t* out, std::size_t capacity, std::chrono::milliseconds timeout) override {
    int done = 0;
    const int rc = libusb_bulk_transfer(require(), kInEndpoint, out, static_cast<int>(capacity), &done,
                                        static_cast<unsigned>(std::max<long>(1, timeout.count())));
    if (rc == LIBUSB_ERROR_TIMEOUT) return static_cast<std::size_t>(done);
    if (rc != 0) throw TransportError(kind_of(rc), std::string("bulk IN: ") + libusb_strerror(rc));
    return static_cast<std::size_t>(done);
  }
  std::string describe() const override { return "usb:" + id_.key(); }
  void set_hotplug_handler(std::function<void(bool)> handler) override {
    std::lock_guard lk(hotplug_m_);
    handler_ = std::move(handler);
  }

 private:
  libusb_device_handle* require() {
    std::lock_guard lk(m_);
    if (!handle_) throw TransportError(ErrorKind::lost, "the board is not open");
    return handle_;
  }
  static int LIBUSB_CALL on_hotplug(libusb_context*, libusb_device*, libusb_hotplug_event event, void* self) {
    auto* t = static_cast<LibusbTransport*>(self);
    std::lock_guard lk(t->hotplug_m_);
    if (t->handler_) t->handler_(event == LIBUSB_HOTPLUG_EVENT_DEVICE_ARRIVED);
    return 0;  // stay registered
  }

  const UsbIdentity id_;
  libusb_context* ctx_ = nullptr;
  libusb_hotplug_callback_handle hotplug_handle_ = 0;
  std::atomic<bool> running_{false};
  std::thread events_;
  mutable std::mutex m_, hotplug_m_;
  libusb_device_handle* handle_ = nullptr;
  std::function<void(bool)> handler_;
};

}  // namespace

std::unique_ptr<UsbTransport> make_libusb_transport(const UsbIdentity& id) {
  return std::make_unique<LibusbTransport>(id);
}

}  // namespace psfcam::drivers::usb
