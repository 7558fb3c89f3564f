# Benchmarks (Google Benchmark): bench/*_bench.cpp → one executable each; bench/run.sh runs them all.
file(GLOB PSFCAM_BENCHES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*_bench.cpp)
foreach(b ${PSFCAM_BENCHES})
  get_filename_component(name ${b} NAME_WE)
  add_executable(${name} ${b} allocator_as_deployed.cpp)
  target_link_libraries(${name} PRIVATE psfcam_optics psfcam_imageio psfcam_sim psfcam_pipeline
    psfcam_proto psfcam_config benchmark::benchmark psfcam_warnings)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/tests/support)
  target_compile_definitions(${name} PRIVATE PSFCAM_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
endforeach()

# The sweep pipeline on the simulator's scenes (docs/results/sweep/scenes.md): on demand too.
add_executable(sweep_scenes sweep_scenes.cpp)
target_link_libraries(sweep_scenes PRIVATE psfcam_sim psfcam_pipeline psfcam_warnings)
target_include_directories(sweep_scenes PRIVATE ${PROJECT_SOURCE_DIR}/tests/support)

# The staircase accuracy table (docs/results/coded/staircase.md): run on demand, not by make bench.
add_executable(coded_staircase coded_staircase.cpp)
target_link_libraries(coded_staircase PRIVATE psfcam_optics psfcam_imageio psfcam_sim psfcam_pipeline psfcam_warnings)
target_include_directories(coded_staircase PRIVATE ${PROJECT_SOURCE_DIR}/tests/support)
target_compile_definitions(coded_staircase PRIVATE PSFCAM_SOURCE_DIR="${PROJECT_SOURCE_DIR}")

# Sweep timing per sync strategy on the simulated rig (bench/run.sh prints its table).
add_executable(sync_timing sync_timing.cpp)
target_link_libraries(sync_timing PRIVATE psfcam_daemon_core psfcam_drivers psfcam_config psfcam_warnings)
target_compile_definitions(sync_timing PRIVATE PSFCAM_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
