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
  SOURCES src/chart_view.cpp src/http_server.cpp src/session_view.cpp ${PSFCAM_WEB_ASSETS}
  DEPS psfcam_imageio psfcam_pipeline psfcam_opencv nlohmann_json::nlohmann_json
  PRIVATE_DEPS Boost::headers spdlog::spdlog Threads::Threads)
target_compile_definitions(psfcam_web PRIVATE BOOST_BEAST_USE_STD_STRING_VIEW)

# The reference charts (docs/results/charts.json): each listed PNG is copied to
# <build>/share/psfcam/charts/<name>.png with the list as index.json, where psfcamd and `psfcam view`
# of this build find them (web::default_charts_dir(): <exe>/../share/psfcam/charts), and from where
# packaging/Packaging.cmake installs them to share/psfcam/charts.
set(PSFCAM_CHARTS_INDEX ${PROJECT_SOURCE_DIR}/docs/results/charts.json)
set_property(DIRECTORY APPEND PROPERTY CMAKE_CONFIGURE_DEPENDS ${PSFCAM_CHARTS_INDEX})
set(PSFCAM_CHARTS_OUT ${PROJECT_BINARY_DIR}/share/psfcam/charts)
file(READ ${PSFCAM_CHARTS_INDEX} charts_json)
string(JSON charts_n LENGTH "${charts_json}" charts)
math(EXPR charts_last "${charts_n} - 1")
set(chart_files ${PSFCAM_CHARTS_OUT}/index.json)
add_custom_command(OUTPUT ${PSFCAM_CHARTS_OUT}/index.json
  COMMAND ${CMAKE_COMMAND} -E copy ${PSFCAM_CHARTS_INDEX} ${PSFCAM_CHARTS_OUT}/index.json
  DEPENDS ${PSFCAM_CHARTS_INDEX})
foreach(i RANGE ${charts_last})
  string(JSON chart_name GET "${charts_json}" charts ${i} name)
  string(JSON chart_source GET "${charts_json}" charts ${i} source)
  # The pattern the server accepts (web/src/chart_view.cpp).
  if(NOT chart_name MATCHES "^[a-z0-9][a-z0-9_-]*$" OR NOT chart_source MATCHES "\\.png$"
     OR NOT EXISTS ${PROJECT_SOURCE_DIR}/docs/results/${chart_source})
    message(FATAL_ERROR "docs/results/charts.json: chart ${i} ('${chart_name}', '${chart_source}') needs a "
            "name of [a-z0-9_-] and an existing .png under docs/results")
  endif()
  add_custom_command(OUTPUT ${PSFCAM_CHARTS_OUT}/${chart_name}.png
    COMMAND ${CMAKE_COMMAND} -E copy ${PROJECT_SOURCE_DIR}/docs/results/${chart_source}
            ${PSFCAM_CHARTS_OUT}/${chart_name}.png
    DEPENDS ${PROJECT_SOURCE_DIR}/docs/results/${chart_source})
  list(APPEND chart_files ${PSFCAM_CHARTS_OUT}/${chart_name}.png)
endforeach()
add_custom_target(psfcam_charts ALL DEPENDS ${chart_files})
add_dependencies(psfcam_web psfcam_charts)
set(PSFCAM_CHART_FILES ${chart_files} PARENT_SCOPE)
