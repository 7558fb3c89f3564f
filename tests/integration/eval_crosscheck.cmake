# The evaluation's independent renderer (eval/render.py) against the simulator (`psfcam simulate`):
# a convention drift in either shows. Needs Debian's python3-numpy, -scipy, -skimage, -tifffile.
find_program(PSFCAM_SYSTEM_PYTHON3 NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
if(PSFCAM_SYSTEM_PYTHON3)
  execute_process(COMMAND ${PSFCAM_SYSTEM_PYTHON3} -c "import numpy, scipy, skimage, tifffile"
    RESULT_VARIABLE psfcam_no_eval_python OUTPUT_QUIET ERROR_QUIET)
  if(psfcam_no_eval_python EQUAL 0)
    add_test(NAME integration.eval_crosscheck
      COMMAND ${PSFCAM_SYSTEM_PYTHON3} -m unittest -v test_crosscheck
      WORKING_DIRECTORY ${PROJECT_SOURCE_DIR}/eval)
    set_tests_properties(integration.eval_crosscheck PROPERTIES LABELS integration TIMEOUT 120
      ENVIRONMENT "PSFCAM_BUILD_DIR=${PROJECT_BINARY_DIR}")
    # the scores' pixel classes (where make eval says the misses are) on maps of known answer
    add_test(NAME integration.eval_score
      COMMAND ${PSFCAM_SYSTEM_PYTHON3} -m unittest -v test_score
      WORKING_DIRECTORY ${PROJECT_SOURCE_DIR}/eval)
    set_tests_properties(integration.eval_score PROPERTIES LABELS integration TIMEOUT 60)
  else()
    message(STATUS "python3-numpy/scipy/skimage/tifffile not found: eval cross-check disabled")
  endif()
endif()
