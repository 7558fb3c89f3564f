# USB rig controller (voice coil, LCoS pattern index, trigger lines) over libusb-1.0.
file(GLOB PSFCAM_USB_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
psfcam_library(psfcam_drivers_usb
  SOURCES ${PSFCAM_USB_SOURCES}
  DEPS psfcam_drivers_iface
  PRIVATE_DEPS PkgConfig::LIBUSB)
