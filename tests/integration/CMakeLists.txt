# Integration tests against real protocol peers: tests/integration/*.cmake each register theirs.
file(GLOB PSFCAM_INTEGRATION_FILES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cmake)
foreach(f ${PSFCAM_INTEGRATION_FILES})
  include(${f})
endforeach()
