# Embed the config schemas so the loader needs no file at run time.
foreach(s psfcamd rig)
  file(READ ${CMAKE_CURRENT_SOURCE_DIR}/schema/${s}.schema.json PSFCAM_SCHEMA_${s})
  set_property(DIRECTORY APPEND PROPERTY CMAKE_CONFIGURE_DEPENDS schema/${s}.schema.json)
endforeach()
configure_file(src/schemas.cpp.in ${CMAKE_CURRENT_BINARY_DIR}/schemas.cpp @ONLY)
psfcam_library(psfcam_config
  SOURCES src/config.cpp ${CMAKE_CURRENT_BINARY_DIR}/schemas.cpp
  DEPS nlohmann_json::nlohmann_json
  PRIVATE_DEPS psfcam_proto)
