# Cameras through libcamera (Debian 12: libcamera 0.0.3), with the sensor's VCM as a focus actuator.
file(GLOB PSFCAM_LIBCAMERA_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
psfcam_library(psfcam_drivers_libcamera
  SOURCES ${PSFCAM_LIBCAMERA_SOURCES}
  DEPS psfcam_drivers_iface
  PRIVATE_DEPS PkgConfig::LIBCAMERA)
