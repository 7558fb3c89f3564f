#pragma once
// The USB rig-controller wire protocol (docs/usb-rig-protocol.md): framing, CRC, and the payload
// of every message. Pure code: no I/O, so both ends can be tested with bytes.

#include <cstddef>
#include <cstdint>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

namespace psfcam::drivers::usb {

inline constexpr std::uint8_t kMagic = 0xA5;
inline constexpr std::uint8_t kProtocolVersion = 1;
inline constexpr std::size_t kHeaderBytes = 6;  // magic, type, seq (u16), length (u16)
inline constexpr std::size_t kCrcBytes = 2;
inline constexpr std::size_t kMaxPayload = 1024;
inline constexpr std::uint8_t kReplyBit = 0x80;

enum class Command : std::uint8_t {
  hello = 0x01,
  time = 0x02,
  coil_move = 0x10,
  coil_stop = 0x11,
  coil_status = 0x12,
  pattern_write = 0x20,
  pattern_commit = 0x21,
  pattern_select = 0x22,
  trigger_pulse = 0x30,
  trigger_level = 0x31,
};
// Board → host without a request.
enum class Event : std::uint8_t { edge = 0xC0, fault = 0xC1 };

enum class Status : std::uint8_t {
  ok = 0,
  bad_request = 1,
  out_of_range = 2,
  busy = 3,
  fault = 4,
  unknown_command = 5
};
const char* to_string(Status s);

struct Message {
  std::uint8_t type = 0;
  std::uint16_t seq = 0;
  std::vector<std::uint8_t> payload;
};

// CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor).
std::uint16_t crc16(const std::uint8_t* data, std::size_t n);

std::vector<std::uint8_t> encode_frame(const Message& m);

// Turns a byte stream into messages: resynchronises on the magic byte, drops frames whose CRC or
// length is wrong and counts them.
class FrameDecoder {
 public:
  void feed(const std::uint8_t* data, std::size_t n);
  std::optional<Message> next();
  std::uint64_t crc_errors() const { return crc_errors_; }
  std::uint64_t skipped_bytes() const { return skipped_bytes_; }
  void clear() { buf_.clear(); }

 private:
  std::vector<std::uint8_t> buf_;
  std::uint64_t crc_errors_ = 0, skipped_bytes_ = 0;
};

// Little-endian payload building and parsing. Reader throws std::out_of_range on a short payload.
class PayloadWriter {
 public:
  PayloadWriter& u8(std::uint8_t v);
  PayloadWriter& u16(std::uint16_t v);
  PayloadWriter& u32(std::uint32_t v);
  PayloadWriter& i32(std::int32_t v);
  PayloadWriter& u64(std::uint64_t v);
  PayloadWriter& bytes(const std::uint8_t* p, std::size_t n);
  std::vector<std::uint8_t> take() { return std::move(out_); }

 private:
  std::vector<std::uint8_t> out_;
};

class PayloadReader {
 public:
  explicit PayloadReader(const std::vector<std::uint8_t>& p) : p_(p) {}
  std::uint8_t u8();
  std::uint16_t u16();
  std::uint32_t u32();
  std::int32_t i32();
  std::int16_t i16();
  std::uint64_t u64();
  std::size_t left() const { return p_.size() - pos_; }

 private:
  void need(std::size_t n) const;
  const std::vector<std::uint8_t>& p_;
  std::size_t pos_ = 0;
};

// Payloads of the replies and events the host parses (after the leading status byte).
struct HelloReply {
  std::uint8_t protocol = 0, fw_major = 0, fw_minor = 0;
  std::uint16_t pattern_slots = 0, lcos_width = 0, lcos_height = 0;
  std::int32_t coil_min_um = 0, coil_max_um = 0;
  std::uint32_t coil_max_speed_um_s = 0;
  std::uint8_t trigger_lines = 0;
  std::uint64_t board_time_us = 0;
};
HelloReply parse_hello(PayloadReader& r);
void write_hello(PayloadWriter& w, const HelloReply& h);

struct CoilStatus {
  std::int32_t position_um = 0;
  bool moving = false, fault = false;
  std::int16_t current_ma = 0;
  std::uint64_t board_time_us = 0;  // when the position was sampled
};
CoilStatus parse_coil_status(PayloadReader& r);
void write_coil_status(PayloadWriter& w, const CoilStatus& s);

struct EdgeEvent {
  std::uint8_t line = 0;
  bool rising = true;
  std::uint64_t board_time_us = 0;
};
EdgeEvent parse_edge(PayloadReader& r);
void write_edge(PayloadWriter& w, const EdgeEvent& e);

// Maps the board's microsecond clock to host CLOCK_MONOTONIC. Each TIME exchange gives a sample
// (host send, host receive, board time); the sample with the shortest round trip bounds the offset
// best, so it is kept, and aged out after `max_age_ns` to follow the crystals' drift.
class BoardClock {
 public:
  void add_sample(std::int64_t host_sent_ns, std::int64_t host_received_ns, std::uint64_t board_us);
  bool valid() const { return valid_; }
  std::int64_t to_host_ns(std::uint64_t board_us) const;
  std::int64_t round_trip_ns() const { return best_rtt_ns_; }

 private:
  bool valid_ = false;
  std::int64_t offset_ns_ = 0, best_rtt_ns_ = 0, sample_at_ns_ = 0;
  static constexpr std::int64_t max_age_ns = 10'000'000'000;
};

}  // namespace psfcam::drivers::usb
