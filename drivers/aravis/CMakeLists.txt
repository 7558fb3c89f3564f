# GigE Vision / USB3 Vision cameras through Aravis 0.8.
file(GLOB PSFCAM_ARAVIS_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
psfcam_library(psfcam_drivers_aravis
  SOURCES ${PSFCAM_ARAVIS_SOURCES}
  DEPS psfcam_drivers_iface
  PRIVATE_DEPS PkgConfig::ARAVIS)
