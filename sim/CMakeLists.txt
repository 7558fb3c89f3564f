file(GLOB_RECURSE PSFCAM_SIM_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
psfcam_library(psfcam_sim
  SOURCES ${PSFCAM_SIM_SOURCES}
  DEPS psfcam_optics psfcam_imageio psfcam_opencv nlohmann_json::nlohmann_json)
# Rig profiles are found by name in the source tree during development (see load_rig).
target_compile_definitions(psfcam_sim PRIVATE PSFCAM_SIM_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
# The sensor model's per-pixel loops take square roots of values that are never negative; without
# errno handling the compiler can vectorise them (about 3x faster exposure of a full frame).
set_source_files_properties(src/sensor.cpp PROPERTIES COMPILE_OPTIONS "-fno-math-errno")
