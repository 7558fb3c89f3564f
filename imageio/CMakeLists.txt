psfcam_library(psfcam_imageio
  SOURCES src/imageio.cpp
  DEPS psfcam_opencv
  PRIVATE_DEPS TIFF::TIFF)
