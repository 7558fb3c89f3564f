cmake_minimum_required(VERSION 3.25)
project(psfcam VERSION 0.1.0 LANGUAGES C CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)

# Debug sections are stored compressed, in the objects and in what is linked from them. Each test
# executable carries the debug information of every library it links (about 150 MB of it), and
# `make test` under CI builds three trees of them; compressed, the trees take about a third of the
# disk. gdb, perf and the sanitizers' symbolisers read the compressed sections as they are.
include(CheckCXXCompilerFlag)
check_cxx_compiler_flag(-gz PSFCAM_HAVE_GZ)
if(PSFCAM_HAVE_GZ)
  add_compile_options(-gz)
  add_link_options(-gz)
endif()

option(PSFCAM_WERROR "Treat warnings as errors" ON)
option(PSFCAM_BUILD_TESTS "Build the tests" ON)
option(PSFCAM_BUILD_BENCH "Build the benchmarks" ON)
option(PSFCAM_FUZZ "Build the libFuzzer targets (needs clang)" OFF)

include(cmake/PsfcamHelpers.cmake)
include(cmake/PsfcamDeps.cmake)

if(PSFCAM_BUILD_TESTS)
  enable_testing()
  include(GoogleTest)
endif()

# Parts, in dependency order (README.md "Layout").
add_subdirectory(imageio)
add_subdirectory(optics)
add_subdirectory(proto)
add_subdirectory(config)
add_subdirectory(sim)
add_subdirectory(drivers)
add_subdirectory(pipeline)
add_subdirectory(web)
add_subdirectory(daemon)
add_subdirectory(tools)
if(PSFCAM_BUILD_BENCH)
  add_subdirectory(bench)
endif()
if(PSFCAM_BUILD_TESTS)
  add_subdirectory(tests)
endif()
if(PSFCAM_FUZZ)
  add_subdirectory(tests/fuzz)
endif()

# Install rules and the Debian package (`make package`).
include(packaging/Packaging.cmake)
