file(GLOB_RECURSE PSFCAM_OPTICS_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
psfcam_library(psfcam_optics
  SOURCES ${PSFCAM_OPTICS_SOURCES}
  DEPS psfcam_imageio psfcam_opencv psfcam_fftw nlohmann_json::nlohmann_json)
