psfcam_library(psfcam_imageio
  SOURCES src/imageio.cpp src/codecs.cpp src/confined.cpp
  DEPS psfcam_opencv
  PRIVATE_DEPS TIFF::TIFF PNG::PNG JPEG::JPEG)
# g++ 12 at -O3 reports a false -Wrestrict inside std::string concatenation (GCC bug 105329).
target_compile_options(psfcam_imageio PRIVATE -Wno-restrict)
