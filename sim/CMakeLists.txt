file(GLOB_RECURSE PSFCAM_SIM_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
psfcam_library(psfcam_sim
  SOURCES ${PSFCAM_SIM_SOURCES}
  DEPS psfcam_optics psfcam_imageio psfcam_opencv nlohmann_json::nlohmann_json)
# Rig profiles are found by name in the source tree during development (see load_rig).
target_compile_definitions(psfcam_sim PRIVATE PSFCAM_SIM_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
