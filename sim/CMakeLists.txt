file(GLOB_RECURSE PSFCAM_SIM_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
psfcam_library(psfcam_sim
  SOURCES ${PSFCAM_SIM_SOURCES}
  DEPS psfcam_optics psfcam_imageio psfcam_opencv nlohmann_json::nlohmann_json)
