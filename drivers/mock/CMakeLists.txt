# Interface library: the device interfaces every backend implements (header + small common code).
add_library(psfcam_drivers_iface ${CMAKE_CURRENT_SOURCE_DIR}/../src/device.cpp ${CMAKE_CURRENT_SOURCE_DIR}/../src/trigger_latency.cpp)
target_include_directories(psfcam_drivers_iface PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/../include)
target_link_libraries(psfcam_drivers_iface PUBLIC psfcam_opencv nlohmann_json::nlohmann_json Threads::Threads
  PRIVATE psfcam_warnings)

file(GLOB PSFCAM_MOCK_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
psfcam_library(psfcam_drivers_mock
  SOURCES ${PSFCAM_MOCK_SOURCES}
  DEPS psfcam_drivers_iface psfcam_sim psfcam_optics)
