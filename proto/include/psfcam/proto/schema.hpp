#pragma once
// A small JSON Schema subset validator, shared by the wire protocol (method parameters) and the
// config loader (daemon config, rig profiles): one schema language for boot config and live control.
// Supported keywords: type (string or list), properties, required, additionalProperties (bool),
// minimum, maximum, exclusiveMinimum, exclusiveMaximum, enum, items, minItems, maxItems, minLength,
// maxLength, default (read by apply_defaults), description (ignored).

#include <nlohmann/json.hpp>
#include <optional>
#include <stdexcept>
#include <string>

namespace psfcam::proto {

struct SchemaViolation {
  std::string path;     // e.g. "params.frame_rate_hz" or "limits.max_clients"
  std::string message;  // what was expected and what was found
};

// First violation found, depth-first in document order; nullopt when `value` conforms.
std::optional<SchemaViolation> validate(const nlohmann::json& schema, const nlohmann::json& value,
                                        const std::string& path = "");

// Copy of `value` with every missing property that has a "default" in `schema` filled in (recursively).
nlohmann::json apply_defaults(const nlohmann::json& schema, const nlohmann::json& value);

}  // namespace psfcam::proto
