# Every library a test may use, and OpenCV's codecs and ximgproc as oracles (the guided filter and
# the graph segmentation are compared with ximgproc's; fixtures are written with cv::imwrite).
find_package(OpenCV 4 REQUIRED COMPONENTS imgcodecs ximgproc)
add_library(psfcam_test_deps INTERFACE)
target_link_libraries(psfcam_test_deps INTERFACE psfcam_optics psfcam_imageio psfcam_proto psfcam_config
  psfcam_sim psfcam_drivers psfcam_pipeline psfcam_daemon_core opencv_imgcodecs opencv_ximgproc)

# tests/unit/<part>/*_test.cpp → one GoogleTest executable per part, label "unit".
file(GLOB PSFCAM_UNIT_DIRS LIST_DIRECTORIES true CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/unit/*)
foreach(dir ${PSFCAM_UNIT_DIRS})
  if(IS_DIRECTORY ${dir})
    get_filename_component(part ${dir} NAME)
    file(GLOB sources CONFIGURE_DEPENDS ${dir}/*_test.cpp)
    if(sources)
      psfcam_test(unit_${part} SOURCES ${sources} DEPS psfcam_test_deps LABELS unit)
    endif()
  endif()
endforeach()

# tiff_seal_test.cpp reads the files with libtiff itself (its headers are in the multiarch include
# folder, which only a native compiler searches without being told).
target_link_libraries(unit_imageio PRIVATE TIFF::TIFF)

add_subdirectory(system)
add_subdirectory(integration)
