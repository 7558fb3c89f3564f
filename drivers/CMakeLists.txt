# Driver interfaces (include/psfcam/drivers/) and one folder per backend.
add_subdirectory(mock)

set(PSFCAM_DRIVER_BACKEND_LIBS psfcam_drivers_mock)
set(PSFCAM_DRIVER_BACKEND_DEFS "")
foreach(backend aravis libcamera modbus gpiod usb)
  string(TOUPPER ${backend} upper)
  if(PSFCAM_WITH_${upper} AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/${backend}/CMakeLists.txt)
    add_subdirectory(${backend})
    list(APPEND PSFCAM_DRIVER_BACKEND_LIBS psfcam_drivers_${backend})
    list(APPEND PSFCAM_DRIVER_BACKEND_DEFS PSFCAM_HAVE_${upper}=1)
  endif()
endforeach()
# The LCoS-as-framebuffer backend needs no package.
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/fbdev/CMakeLists.txt)
  add_subdirectory(fbdev)
  list(APPEND PSFCAM_DRIVER_BACKEND_LIBS psfcam_drivers_fbdev)
  list(APPEND PSFCAM_DRIVER_BACKEND_DEFS PSFCAM_HAVE_FBDEV=1)
endif()

add_library(psfcam_drivers src/factory.cpp src/sim_gpio_chip.cpp src/sim_usb_board.cpp
  src/sim_libcamera_session.cpp)
target_link_libraries(psfcam_drivers PUBLIC psfcam_drivers_iface ${PSFCAM_DRIVER_BACKEND_LIBS} PRIVATE psfcam_warnings)
target_compile_definitions(psfcam_drivers PRIVATE ${PSFCAM_DRIVER_BACKEND_DEFS})
