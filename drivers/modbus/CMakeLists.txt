# Focus actuators behind a Modbus RTU or TCP motion controller (libmodbus).
file(GLOB PSFCAM_MODBUS_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
psfcam_library(psfcam_drivers_modbus
  SOURCES ${PSFCAM_MODBUS_SOURCES}
  DEPS psfcam_drivers_iface
  PRIVATE_DEPS PkgConfig::LIBMODBUS)
