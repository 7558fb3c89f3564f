file(GLOB PSFCAM_DAEMON_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp ${CMAKE_CURRENT_SOURCE_DIR}/src/sync/*.cpp)
list(REMOVE_ITEM PSFCAM_DAEMON_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/src/main.cpp)
psfcam_library(psfcam_daemon_core
  SOURCES ${PSFCAM_DAEMON_SOURCES}
  DEPS psfcam_proto psfcam_config psfcam_drivers psfcam_pipeline psfcam_optics psfcam_imageio
       psfcam_web psfcam_asio spdlog::spdlog)
if(PSFCAM_WITH_SYSTEMD)
  target_link_libraries(psfcam_daemon_core PRIVATE PkgConfig::SYSTEMD)
  target_compile_definitions(psfcam_daemon_core PRIVATE PSFCAM_HAVE_SYSTEMD=1)
endif()
add_executable(psfcamd src/main.cpp)
target_link_libraries(psfcamd PRIVATE psfcam_daemon_core CLI11::CLI11 psfcam_warnings)
target_compile_definitions(psfcam_daemon_core PRIVATE
  PSFCAM_SOURCE_APERTURE_BANK="${PROJECT_SOURCE_DIR}/config/apertures"
  PSFCAM_VERSION="${PROJECT_VERSION}")
