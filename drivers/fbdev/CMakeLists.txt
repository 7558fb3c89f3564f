# LCoS programmable aperture shown as a second display: a Linux framebuffer (/dev/fbN) or a file
# with configured geometry. Needs no package.
file(GLOB PSFCAM_FBDEV_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
psfcam_library(psfcam_drivers_fbdev
  SOURCES ${PSFCAM_FBDEV_SOURCES}
  DEPS psfcam_drivers_iface)
