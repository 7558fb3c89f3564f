# Aravis backend against arv-fake-gv-camera on 127.0.0.1 (label "integration").
# The fake camera binds the fixed GVCP port 3956, so these tests hold one resource lock.
find_program(PSFCAM_ARV_FAKE_GV_CAMERA NAMES arv-fake-gv-camera-0.8 arv-fake-gv-camera)
if(TARGET psfcam_drivers_aravis AND PSFCAM_ARV_FAKE_GV_CAMERA)
  add_executable(integration_aravis ${CMAKE_CURRENT_LIST_DIR}/aravis_camera_test.cpp)
  target_link_libraries(integration_aravis PRIVATE psfcam_drivers_aravis GTest::gtest GTest::gtest_main
    psfcam_warnings)
  target_compile_definitions(integration_aravis PRIVATE ARV_FAKE_GV_CAMERA="${PSFCAM_ARV_FAKE_GV_CAMERA}")
  gtest_discover_tests(integration_aravis
    TEST_PREFIX "integration."
    PROPERTIES LABELS integration TIMEOUT 60 RESOURCE_LOCK arv_fake_gv_camera
    DISCOVERY_TIMEOUT 30)
endif()
