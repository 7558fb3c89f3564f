# System tests: Python unittest files that start psfcamd in a temporary folder and drive it over
# its socket (python client, psfcam CLI, socat). Each test_*.py is one ctest entry, label "system".
find_package(Python3 REQUIRED COMPONENTS Interpreter)
file(GLOB PSFCAM_SYSTEM_TESTS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_*.py)
foreach(t ${PSFCAM_SYSTEM_TESTS})
  get_filename_component(name ${t} NAME_WE)
  add_test(NAME system.${name} COMMAND ${Python3_EXECUTABLE} -m unittest -v ${name}
           WORKING_DIRECTORY ${CMAKE_CURRENT_SOURCE_DIR})
  set_tests_properties(system.${name} PROPERTIES LABELS system TIMEOUT 600
    ENVIRONMENT "PSFCAM_BUILD_DIR=${PROJECT_BINARY_DIR};PSFCAM_SOURCE_DIR=${PROJECT_SOURCE_DIR};PYTHONPATH=${PROJECT_SOURCE_DIR}/clients/python:${CMAKE_CURRENT_SOURCE_DIR}")
endforeach()

# The viewer's tests use Debian's python3-selenium and python3-websocket (scripts/install-deps.sh),
# so they run on the system interpreter those packages belong to.
find_program(PSFCAM_SYSTEM_PYTHON python3 PATHS /usr/bin NO_DEFAULT_PATH REQUIRED)
foreach(name viewer_http viewer_browser)
  add_test(NAME system.${name} COMMAND ${PSFCAM_SYSTEM_PYTHON} -m unittest -v ${name}
           WORKING_DIRECTORY ${CMAKE_CURRENT_SOURCE_DIR})
  set_tests_properties(system.${name} PROPERTIES LABELS system TIMEOUT 600
    ENVIRONMENT "PSFCAM_BUILD_DIR=${PROJECT_BINARY_DIR};PSFCAM_SOURCE_DIR=${PROJECT_SOURCE_DIR};PYTHONPATH=${PROJECT_SOURCE_DIR}/clients/python:${CMAKE_CURRENT_SOURCE_DIR}")
endforeach()
