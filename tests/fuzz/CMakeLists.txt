# libFuzzer targets (clang, preset "fuzz"); scripts/run-fuzzers.sh runs them.
foreach(t protocol config structured)
  add_executable(fuzz_${t} fuzz_${t}.cpp)
  target_link_libraries(fuzz_${t} PRIVATE psfcam_proto psfcam_config)
  target_link_options(fuzz_${t} PRIVATE -fsanitize=fuzzer,address,undefined)
endforeach()
