# psfcam_web: the browser viewer's HTTP server (Boost.Beast) and its static files, embedded in the
# binary by embed_static.cmake at build time (web/static/ is served as is: no build step).
file(GLOB PSFCAM_WEB_STATIC CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/static/*)
set(PSFCAM_WEB_ASSETS ${CMAKE_CURRENT_BINARY_DIR}/web_assets.cpp)
add_custom_command(OUTPUT ${PSFCAM_WEB_ASSETS}
  COMMAND ${CMAKE_COMMAND} -DSTATIC_DIR=${CMAKE_CURRENT_SOURCE_DIR}/static -DOUT=${PSFCAM_WEB_ASSETS}
          -P ${CMAKE_CURRENT_SOURCE_DIR}/embed_static.cmake
  DEPENDS ${PSFCAM_WEB_STATIC} ${CMAKE_CURRENT_SOURCE_DIR}/embed_static.cmake
  COMMENT "Embedding web/static")
find_package(Boost 1.74 REQUIRED)
psfcam_library(psfcam_web
  SOURCES src/http_server.cpp src/session_view.cpp ${PSFCAM_WEB_ASSETS}
  DEPS psfcam_imageio psfcam_pipeline psfcam_opencv nlohmann_json::nlohmann_json
  PRIVATE_DEPS Boost::headers spdlog::spdlog Threads::Threads)
target_compile_definitions(psfcam_web PRIVATE BOOST_BEAST_USE_STD_STRING_VIEW)
