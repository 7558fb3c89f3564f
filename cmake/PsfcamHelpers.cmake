# Shared compile settings for every psfcam target.
add_library(psfcam_warnings INTERFACE)
target_compile_options(psfcam_warnings INTERFACE -Wall -Wextra -Wpedantic)
# sqrt, floor and the like need not set errno (no psfcam code reads it after a math call): without
# this, GCC keeps every std::sqrt in a pixel loop as a scalar call with an error check, and the loop
# is not vectorised. Results are unchanged (IEEE sqrt is exact either way; no reassociation).
target_compile_options(psfcam_warnings INTERFACE -fno-math-errno)
if(PSFCAM_WERROR)
  target_compile_options(psfcam_warnings INTERFACE -Werror)
endif()

# psfcam_library(NAME part SOURCES ... DEPS ...)
# A part library: public headers under <part>/include/psfcam/<part>/.
function(psfcam_library name)
  cmake_parse_arguments(ARG "" "" "SOURCES;DEPS;PRIVATE_DEPS" ${ARGN})
  add_library(${name} ${ARG_SOURCES})
  target_include_directories(${name} PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
  target_link_libraries(${name} PUBLIC ${ARG_DEPS} PRIVATE psfcam_warnings ${ARG_PRIVATE_DEPS})
endfunction()

# psfcam_test(NAME exe SOURCES ... DEPS ... LABELS ...)
# A GoogleTest executable; every TEST becomes a ctest entry carrying LABELS.
function(psfcam_test name)
  cmake_parse_arguments(ARG "" "TIMEOUT" "SOURCES;DEPS;LABELS" ${ARGN})
  if(NOT ARG_TIMEOUT)
    set(ARG_TIMEOUT 300)
  endif()
  set(discovery_timeout 60)
  # Under an emulator (the arm64 cross build runs its tests in qemu-user) the same work takes
  # several times longer.
  if(CMAKE_CROSSCOMPILING_EMULATOR)
    math(EXPR ARG_TIMEOUT "${ARG_TIMEOUT} * 5")
    set(discovery_timeout 300)
  endif()
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE ${ARG_DEPS} GTest::gtest GTest::gtest_main GTest::gmock psfcam_warnings)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/tests/support)
  target_compile_definitions(${name} PRIVATE
    PSFCAM_SOURCE_DIR="${PROJECT_SOURCE_DIR}" PSFCAM_BINARY_DIR="${PROJECT_BINARY_DIR}")
  gtest_discover_tests(${name}
    TEST_PREFIX "${name}."
    PROPERTIES LABELS "${ARG_LABELS}" TIMEOUT ${ARG_TIMEOUT}
    DISCOVERY_TIMEOUT ${discovery_timeout})
endfunction()
