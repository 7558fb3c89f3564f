# A stack captured through psfcamd from arv-fake-gv-camera (label "integration"); needs the daemon,
# the Python client and the Aravis backend. Shares the fake camera's fixed port with aravis.cmake.
find_program(PSFCAM_ARV_FAKE_GV_CAMERA NAMES arv-fake-gv-camera-0.8 arv-fake-gv-camera)
find_program(PSFCAM_SYSTEM_PYTHON3 NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
if(TARGET psfcamd AND TARGET psfcam_drivers_aravis AND PSFCAM_ARV_FAKE_GV_CAMERA AND PSFCAM_SYSTEM_PYTHON3
   AND EXISTS ${PROJECT_SOURCE_DIR}/clients/python/psfcam.py)
  # With pymodbus, the sweep runs on the Modbus controller simulation (a real-protocol focus peer).
  execute_process(COMMAND ${PSFCAM_SYSTEM_PYTHON3} -c "import pymodbus" RESULT_VARIABLE psfcam_no_pymodbus_it
    OUTPUT_QUIET ERROR_QUIET)
  set(psfcam_aravis_modbus_arg "")
  if(psfcam_no_pymodbus_it EQUAL 0 AND TARGET psfcam_drivers_modbus)
    set(psfcam_aravis_modbus_arg --modbus-sim ${CMAKE_CURRENT_LIST_DIR}/modbus_controller_sim.py)
  endif()
  add_test(NAME integration.aravis_daemon_stack
    COMMAND ${PSFCAM_SYSTEM_PYTHON3} ${CMAKE_CURRENT_LIST_DIR}/aravis_daemon_test.py
      --psfcamd $<TARGET_FILE:psfcamd> --fake-camera ${PSFCAM_ARV_FAKE_GV_CAMERA}
      --client-dir ${PROJECT_SOURCE_DIR}/clients/python ${psfcam_aravis_modbus_arg})
  set_tests_properties(integration.aravis_daemon_stack PROPERTIES
    LABELS integration TIMEOUT 180 RESOURCE_LOCK arv_fake_gv_camera)
endif()
