// The USB rig-controller wire protocol: framing, CRC and payload encoding.
#include "psfcam/drivers/usb/rig_protocol.hpp"

#include <algorithm>

namespace psfcam::drivers::usb {

const char* to_string(Status s) {
  switch (s) {
    case Status::ok:
      return "ok";
    case Status::bad_request:
      return "bad request";
    case Status::out_of_range:
      return "out of range";
    case Status::busy:
      return "busy";
    case Status::fault:
      return "fault";
    case Status::unknown_command:
      return "unknown command";
  }
  return "unknown status";
}

std::uint16_t crc16(const std::uint8_t* data, std::size_t n) {
  std::uint16_t crc = 0xFFFF;
  for (std::size_t i = 0; i < n; ++i) {
    crc = static_cast<std::uint16_t>(crc ^ (data[i] << 8));
    for (int b = 0; b < 8; ++b)
      crc = static_cast<std::uint16_t>((crc & 0x8000) ? (crc << 1) ^ 0x1021 : crc << 1);
  }
  return crc;
}

std::vector<std::uint8_t> encode_frame(const Message& m) {
  if (m.payload.size() > kMaxPayload)
    throw std::length_error("payload longer than " + std::to_string(kMaxPayload));
  // Sized once and written by index (GCC 12 at -O3 misreads initializer-list inserts as overflows).
  const std::size_t body = kHeaderBytes + m.payload.size();
  std::vector<std::uint8_t> f(body + kCrcBytes);
  const auto n = static_cast<std::uint16_t>(m.payload.size());
  f[0] = kMagic;
  f[1] = m.type;
  f[2] = static_cast<std::uint8_t>(m.seq & 0xFF);
  f[3] = static_cast<std::uint8_t>(m.seq >> 8);
  f[4] = static_cast<std::uint8_t>(n & 0xFF);
  f[5] = static_cast<std::uint8_t>(n >> 8);
  std::copy(m.payload.begin(), m.payload.end(), f.begin() + static_cast<std::ptrdiff_t>(kHeaderBytes));
  const std::uint16_t crc = crc16(f.data(), body);
  f[body] = static_cast<std::uint8_t>(crc & 0xFF);
  f[body + 1] = static_cast<std::uint8_t>(crc >> 8);
  return f;
}

void FrameDecoder::feed(const std::uint8_t* data, std::size_t n) { buf_.insert(buf_.end(), data, data + n); }

std::optional<Message> FrameDecoder::next() {
  for (;;) {
    const auto start = std::find(buf_.begin(), buf_.end(), kMagic);
    skipped_bytes_ += static_cast<std::uint64_t>(start - buf_.begin());
    buf_.erase(buf_.begin(), start);
    if (buf_.size() < kHeaderBytes) return std::nullopt;
    const std::size_t n = buf_[4] | (buf_[5] << 8);
    if (n > kMaxPayload) {  // not a header: skip this magic byte and look again
      buf_.erase(buf_.begin());
      ++skipped_bytes_;
      continue;
    }
    const std::size_t total = kHeaderBytes + n + kCrcBytes;
    if (buf_.size() < total) return std::nullopt;
    const std::uint16_t got = static_cast<std::uint16_t>(buf_[total - 2] | (buf_[total - 1] << 8));
    if (crc16(buf_.data(), total - kCrcBytes) != got) {
      ++crc_errors_;
      buf_.erase(buf_.begin());
      continue;
    }
    Message m;
    m.type = buf_[1];
    m.seq = static_cast<std::uint16_t>(buf_[2] | (buf_[3] << 8));
    m.payload.assign(buf_.begin() + kHeaderBytes,
                     buf_.begin() + static_cast<std::ptrdiff_t>(kHeaderBytes + n));
    buf_.erase(buf_.begin(), buf_.begin() + static_cast<std::ptrdiff_t>(total));
    return m;
  }
}

PayloadWriter& PayloadWriter::u8(std::uint8_t v) {
  out_.push_back(v);
  return *this;
}
PayloadWriter& PayloadWriter::u16(std::uint16_t v) {
  for (int i = 0; i < 2; ++i) out_.push_back(static_cast<std::uint8_t>(v >> (8 * i)));
  return *this;
}
PayloadWriter& PayloadWriter::u32(std::uint32_t v) {
  for (int i = 0; i < 4; ++i) out_.push_back(static_cast<std::uint8_t>(v >> (8 * i)));
  return *this;
}
PayloadWriter& PayloadWriter::i32(std::int32_t v) { return u32(static_cast<std::uint32_t>(v)); }
PayloadWriter& PayloadWriter::u64(std::uint64_t v) {
  for (int i = 0; i < 8; ++i) out_.push_back(static_cast<std::uint8_t>(v >> (8 * i)));
  return *this;
}
PayloadWriter& PayloadWriter::bytes(const std::uint8_t* p, std::size_t n) {
  out_.insert(out_.end(), p, p + n);
  return *this;
}

void PayloadReader::need(std::size_t n) const {
  if (pos_ + n > p_.size())
    throw std::out_of_range("payload too short: needs " + std::to_string(pos_ + n) + " bytes, has " +
                            std::to_string(p_.size()));
}
std::uint8_t PayloadReader::u8() {
  need(1);
  return p_[pos_++];
}
std::uint16_t PayloadReader::u16() {
  need(2);
  const auto v = static_cast<std::uint16_t>(p_[pos_] | (p_[pos_ + 1] << 8));
  pos_ += 2;
  return v;
}
std::uint32_t PayloadReader::u32() {
  need(4);
  std::uint32_t v = 0;
  for (int i = 3; i >= 0; --i) v = (v << 8) | p_[pos_ + static_cast<std::size_t>(i)];
  pos_ += 4;
  return v;
}
std::int32_t PayloadReader::i32() { return static_cast<std::int32_t>(u32()); }
std::int16_t PayloadReader::i16() { return static_cast<std::int16_t>(u16()); }
std::uint64_t PayloadReader::u64() {
  need(8);
  std::uint64_t v = 0;
  for (int i = 7; i >= 0; --i) v = (v << 8) | p_[pos_ + static_cast<std::size_t>(i)];
  pos_ += 8;
  return v;
}

HelloReply parse_hello(PayloadReader& r) {
  HelloReply h;
  h.protocol = r.u8();
  h.fw_major = r.u8();
  h.fw_minor = r.u8();
  h.pattern_slots = r.u16();
  h.lcos_width = r.u16();
  h.lcos_height = r.u16();
  h.coil_min_um = r.i32();
  h.coil_max_um = r.i32();
  h.coil_max_speed_um_s = r.u32();
  h.trigger_lines = r.u8();
  h.board_time_us = r.u64();
  return h;
}
void write_hello(PayloadWriter& w, const HelloReply& h) {
  w.u8(h.protocol).u8(h.fw_major).u8(h.fw_minor).u16(h.pattern_slots).u16(h.lcos_width).u16(h.lcos_height);
  w.i32(h.coil_min_um).i32(h.coil_max_um).u32(h.coil_max_speed_um_s).u8(h.trigger_lines).u64(h.board_time_us);
}

CoilStatus parse_coil_status(PayloadReader& r) {
  CoilStatus s;
  s.position_um = r.i32();
  const std::uint8_t flags = r.u8();
  s.moving = flags & 1;
  s.fault = flags & 2;
  s.current_ma = r.i16();
  s.board_time_us = r.u64();
  return s;
}
void write_coil_status(PayloadWriter& w, const CoilStatus& s) {
  w.i32(s.position_um).u8(static_cast<std::uint8_t>((s.moving ? 1 : 0) | (s.fault ? 2 : 0)));
  w.u16(static_cast<std::uint16_t>(s.current_ma)).u64(s.board_time_us);
}

EdgeEvent parse_edge(PayloadReader& r) {
  EdgeEvent e;
  e.line = r.u8();
  e.rising = r.u8() != 0;
  e.board_time_us = r.u64();
  return e;
}
void write_edge(PayloadWriter& w, const EdgeEvent& e) {
  w.u8(e.line).u8(e.rising ? 1 : 0).u64(e.board_time_us);
}

void BoardClock::add_sample(std::int64_t host_sent_ns, std::int64_t host_received_ns,
                            std::uint64_t board_us) {
  const std::int64_t rtt = host_received_ns - host_sent_ns;
  const bool stale = host_received_ns - sample_at_ns_ > max_age_ns;
  if (valid_ && rtt > best_rtt_ns_ && !stale) return;
  // The board read its clock somewhere inside the round trip; the midpoint is the best guess.
  offset_ns_ = host_sent_ns + rtt / 2 - static_cast<std::int64_t>(board_us) * 1000;
  best_rtt_ns_ = rtt;
  sample_at_ns_ = host_received_ns;
  valid_ = true;
}

std::int64_t BoardClock::to_host_ns(std::uint64_t board_us) const {
  return static_cast<std::int64_t>(board_us) * 1000 + offset_ns_;
}

}  // namespace psfcam::drivers::usb
