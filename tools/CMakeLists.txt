# psfcam: the command-line client and offline processor. Each subcommand is one cmd_*.cpp.
file(GLOB PSFCAM_TOOL_COMMANDS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cmd_*.cpp)
add_executable(psfcam main.cpp commands.cpp cli_util.cpp batch.cpp ${PSFCAM_TOOL_COMMANDS})
target_include_directories(psfcam PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(psfcam PRIVATE psfcam_proto psfcam_pipeline psfcam_sim psfcam_optics psfcam_imageio
  psfcam_config psfcam_web CLI11::CLI11 spdlog::spdlog psfcam_warnings)
target_compile_definitions(psfcam PRIVATE PSFCAM_VERSION="${PROJECT_VERSION}")
