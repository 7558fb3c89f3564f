# Embed the method schema so the daemon and the CLI need no file at run time.
file(READ ${CMAKE_CURRENT_SOURCE_DIR}/schema/methods.json PSFCAM_METHODS_JSON)
configure_file(src/methods_schema.cpp.in ${CMAKE_CURRENT_BINARY_DIR}/methods_schema.cpp @ONLY)
set_property(DIRECTORY APPEND PROPERTY CMAKE_CONFIGURE_DEPENDS schema/methods.json)
psfcam_library(psfcam_proto
  SOURCES src/protocol.cpp src/schema.cpp src/client.cpp ${CMAKE_CURRENT_BINARY_DIR}/methods_schema.cpp
  DEPS nlohmann_json::nlohmann_json)
