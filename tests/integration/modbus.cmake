# Modbus focus actuator against a pymodbus controller simulation on a free loopback port.
find_program(PSFCAM_SYSTEM_PYTHON3 NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
if(TARGET psfcam_drivers_modbus AND PSFCAM_SYSTEM_PYTHON3)
  execute_process(COMMAND ${PSFCAM_SYSTEM_PYTHON3} -c "import pymodbus" RESULT_VARIABLE psfcam_no_pymodbus
    OUTPUT_QUIET ERROR_QUIET)
  if(psfcam_no_pymodbus EQUAL 0)
    add_executable(integration_modbus ${CMAKE_CURRENT_LIST_DIR}/modbus_actuator_test.cpp)
    target_link_libraries(integration_modbus PRIVATE psfcam_drivers_modbus GTest::gtest GTest::gtest_main
      psfcam_warnings)
    target_compile_definitions(integration_modbus PRIVATE PSFCAM_PYTHON3="${PSFCAM_SYSTEM_PYTHON3}"
      MODBUS_SIM_SCRIPT="${CMAKE_CURRENT_LIST_DIR}/modbus_controller_sim.py")
    gtest_discover_tests(integration_modbus
      TEST_PREFIX "integration."
      PROPERTIES LABELS integration TIMEOUT 60
      DISCOVERY_TIMEOUT 30)
  else()
    message(STATUS "python3-pymodbus not found: Modbus integration tests disabled")
  endif()
endif()
