# Third-party dependencies (Debian 12 packages; scripts/install-deps.sh installs them).
find_package(PkgConfig REQUIRED)
find_package(Threads REQUIRED)
# OpenCV's imgcodecs and ximgproc are not linked by the binaries or libraries: Debian's imgcodecs
# needs libgdal, which loads about a hundred more shared libraries at every start (imageio and
# pipeline README). Tests link both as oracles (tests/CMakeLists.txt).
find_package(OpenCV 4 REQUIRED COMPONENTS core imgproc calib3d video)
find_package(PNG REQUIRED)
find_package(JPEG REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_package(spdlog REQUIRED)
find_package(CLI11 REQUIRED)
find_package(TIFF REQUIRED)
pkg_check_modules(FFTW3F REQUIRED IMPORTED_TARGET fftw3f)
find_library(FFTW3F_THREADS_LIB fftw3f_threads REQUIRED)
add_library(psfcam_fftw INTERFACE)
target_link_libraries(psfcam_fftw INTERFACE PkgConfig::FFTW3F ${FFTW3F_THREADS_LIB} Threads::Threads)

find_path(ASIO_INCLUDE_DIR asio.hpp REQUIRED)
add_library(psfcam_asio INTERFACE)
target_include_directories(psfcam_asio SYSTEM INTERFACE ${ASIO_INCLUDE_DIR})
target_compile_definitions(psfcam_asio INTERFACE ASIO_STANDALONE ASIO_NO_DEPRECATED)
target_link_libraries(psfcam_asio INTERFACE Threads::Threads)

add_library(psfcam_opencv INTERFACE)
target_include_directories(psfcam_opencv SYSTEM INTERFACE ${OpenCV_INCLUDE_DIRS})
target_link_libraries(psfcam_opencv INTERFACE opencv_core opencv_imgproc opencv_calib3d opencv_video)

pkg_check_modules(SYSTEMD IMPORTED_TARGET libsystemd)

# Hardware backends: ON by default when their package is found.
pkg_check_modules(ARAVIS IMPORTED_TARGET aravis-0.8)
pkg_check_modules(LIBCAMERA IMPORTED_TARGET libcamera)
pkg_check_modules(LIBMODBUS IMPORTED_TARGET libmodbus)
pkg_check_modules(LIBGPIOD IMPORTED_TARGET libgpiod)
pkg_check_modules(LIBUSB IMPORTED_TARGET libusb-1.0)
option(PSFCAM_WITH_ARAVIS "Aravis camera backend" ${ARAVIS_FOUND})
option(PSFCAM_WITH_LIBCAMERA "libcamera backend" ${LIBCAMERA_FOUND})
option(PSFCAM_WITH_MODBUS "Modbus focus-actuator backend" ${LIBMODBUS_FOUND})
option(PSFCAM_WITH_GPIOD "gpiod trigger backend" ${LIBGPIOD_FOUND})
option(PSFCAM_WITH_USB "USB rig-controller backend" ${LIBUSB_FOUND})
option(PSFCAM_WITH_SYSTEMD "sd_notify support" ${SYSTEMD_FOUND})

if(PSFCAM_BUILD_TESTS)
  find_package(GTest REQUIRED)
endif()
if(PSFCAM_BUILD_BENCH)
  find_package(benchmark REQUIRED)
endif()
