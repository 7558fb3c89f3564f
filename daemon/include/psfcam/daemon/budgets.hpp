#pragma once
// The daemon's fixed cost budgets for client requests (docs/security.md lists them): each method
// computes the size of what it would build from its validated params and refuses past these with
// limit_exceeded naming the limit, before allocating. Configurable limits (max_frames_per_stack,
// max_queued_jobs ...) are in the config; these bound what no configuration needs to change.

#include <cstdint>

namespace psfcam::daemon {

// aperture.optimize: population × generations criterion evaluations (defaults 4000 × 80 single,
// 1000 × 30 pair: the budgets allow about 30 times the defaults).
constexpr double kMaxSingleEvaluations = 10'000'000;
constexpr double kMaxPairEvaluations = 1'000'000;

// Pattern files (aperture.evaluate / upload, capture patterns).
constexpr std::uint64_t kMaxPatternFileBytes = 4u << 20;    // a 256 x 256 JSON pattern is ~0.5 MiB
constexpr std::uint64_t kMaxPatternPixels = 1024u * 1024u;  // the bank's PNGs: 33 cells at 16 px per cell
constexpr int kMaxPatternCells = 256;                       // N x N transmittances, N at most this

}  // namespace psfcam::daemon
