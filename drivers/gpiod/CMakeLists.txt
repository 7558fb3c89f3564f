# Trigger lines on a GPIO chip through the libgpiod 1.6 C API.
file(GLOB PSFCAM_GPIOD_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
psfcam_library(psfcam_drivers_gpiod
  SOURCES ${PSFCAM_GPIOD_SOURCES}
  DEPS psfcam_drivers_iface
  PRIVATE_DEPS PkgConfig::LIBGPIOD)
