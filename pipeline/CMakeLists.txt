file(GLOB_RECURSE PSFCAM_PIPELINE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
psfcam_library(psfcam_pipeline
  SOURCES ${PSFCAM_PIPELINE_SOURCES}
  DEPS psfcam_optics psfcam_imageio psfcam_opencv psfcam_fftw nlohmann_json::nlohmann_json)
