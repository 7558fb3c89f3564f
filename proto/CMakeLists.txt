psfcam_library(psfcam_proto
  SOURCES src/protocol.cpp src/client.cpp
  DEPS nlohmann_json::nlohmann_json psfcam_asio)
target_compile_definitions(psfcam_proto PRIVATE PSFCAM_PROTO_SCHEMA_DIR="${CMAKE_CURRENT_SOURCE_DIR}/schema")
