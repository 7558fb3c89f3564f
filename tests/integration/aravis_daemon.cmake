# A stack captured through psfcamd from arv-fake-gv-camera (label "integration"); needs the daemon,
# the Python client and the Aravis backend. Shares the fake camera's fixed port with aravis.cmake.
find_program(PSFCAM_ARV_FAKE_GV_CAMERA NAMES arv-fake-gv-camera-0.8 arv-fake-gv-camera)
find_program(PSFCAM_SYSTEM_PYTHON3 NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
if(TARGET psfcamd AND TARGET psfcam_drivers_aravis AND PSFCAM_ARV_FAKE_GV_CAMERA AND PSFCAM_SYSTEM_PYTHON3
   AND EXISTS ${PROJECT_SOURCE_DIR}/clients/python/psfcam.py)
  add_test(NAME integration.aravis_daemon_stack
    COMMAND ${PSFCAM_SYSTEM_PYTHON3} ${CMAKE_CURRENT_LIST_DIR}/aravis_daemon_test.py
      --psfcamd $<TARGET_FILE:psfcamd> --fake-camera ${PSFCAM_ARV_FAKE_GV_CAMERA}
      --client-dir ${PROJECT_SOURCE_DIR}/clients/python)
  set_tests_properties(integration.aravis_daemon_stack PROPERTIES
    LABELS integration TIMEOUT 120 RESOURCE_LOCK arv_fake_gv_camera)
endif()
