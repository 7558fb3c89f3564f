psfcam_library(psfcam_config
  SOURCES src/config.cpp src/schema.cpp
  DEPS nlohmann_json::nlohmann_json)
