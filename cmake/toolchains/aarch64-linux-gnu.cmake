# Cross build for 64-bit Arm Linux (aarch64) on a Debian 12 x86-64 host: the compilers from
# crossbuild-essential-arm64, the target's libraries from Debian's arm64 packages. Those are either
# unpacked into a sysroot (PSFCAM_ARM64_SYSROOT, default build/arm64-sysroot, which
# scripts/cross-arm64.sh fills) or, without one, installed as multiarch :arm64 packages in
# /usr/lib/aarch64-linux-gnu. With qemu-user, test executables (gtest discovery, ctest) run emulated.
set(CMAKE_SYSTEM_NAME Linux)
set(CMAKE_SYSTEM_PROCESSOR aarch64)
set(PSFCAM_CROSS_TRIPLET aarch64-linux-gnu)
set(CMAKE_C_COMPILER ${PSFCAM_CROSS_TRIPLET}-gcc)
set(CMAKE_CXX_COMPILER ${PSFCAM_CROSS_TRIPLET}-g++)

if(NOT DEFINED PSFCAM_ARM64_SYSROOT)
  set(PSFCAM_ARM64_SYSROOT ${CMAKE_CURRENT_LIST_DIR}/../../build/arm64-sysroot)
endif()
get_filename_component(PSFCAM_ARM64_SYSROOT ${PSFCAM_ARM64_SYSROOT} ABSOLUTE)
# try_compile projects read this file again: they get the same sysroot.
list(APPEND CMAKE_TRY_COMPILE_PLATFORM_VARIABLES PSFCAM_ARM64_SYSROOT)

# Libraries, headers and CMake packages: the target's (the multiarch folders <prefix>/lib/aarch64-linux-gnu
# under the sysroot, the cross libc's root, /usr), programs: the host's.
set(CMAKE_LIBRARY_ARCHITECTURE ${PSFCAM_CROSS_TRIPLET})
set(CMAKE_FIND_ROOT_PATH /usr/${PSFCAM_CROSS_TRIPLET})
set(_psfcam_pc_libdir /usr/lib/${PSFCAM_CROSS_TRIPLET}/pkgconfig:/usr/share/pkgconfig)
if(IS_DIRECTORY ${PSFCAM_ARM64_SYSROOT}/usr/lib/${PSFCAM_CROSS_TRIPLET})
  list(PREPEND CMAKE_FIND_ROOT_PATH ${PSFCAM_ARM64_SYSROOT})
  # The sysroot's shared libraries need each other at link time; the few that are not Multi-Arch
  # (libgdal32's libarmadillo11, libhdf4-0-alt, libogdi4.1) are in /usr/lib.
  set(_psfcam_libdirs ${PSFCAM_ARM64_SYSROOT}/usr/lib/${PSFCAM_CROSS_TRIPLET} ${PSFCAM_ARM64_SYSROOT}/lib/${PSFCAM_CROSS_TRIPLET}
      ${PSFCAM_ARM64_SYSROOT}/usr/lib)
  list(JOIN _psfcam_libdirs ":" _psfcam_rpath_link)
  foreach(kind EXE SHARED MODULE)
    set(CMAKE_${kind}_LINKER_FLAGS_INIT "-Wl,-rpath-link,${_psfcam_rpath_link}")
  endforeach()
  # pkg-config reads the sysroot's .pc files and prefixes their paths with it.
  set(ENV{PKG_CONFIG_SYSROOT_DIR} ${PSFCAM_ARM64_SYSROOT})
  set(_psfcam_pc_libdir ${PSFCAM_ARM64_SYSROOT}/usr/lib/${PSFCAM_CROSS_TRIPLET}/pkgconfig:${PSFCAM_ARM64_SYSROOT}/usr/share/pkgconfig)
  set(_psfcam_qemu_root ${PSFCAM_ARM64_SYSROOT})
  # Under qemu's -L root the libraries are where they are on a board: no build-tree RPATH naming
  # this machine's sysroot.
  set(CMAKE_SKIP_BUILD_RPATH TRUE)
else()
  set(_psfcam_qemu_root /usr/${PSFCAM_CROSS_TRIPLET})
endif()
set(CMAKE_FIND_ROOT_PATH_MODE_PROGRAM NEVER)
set(CMAKE_FIND_ROOT_PATH_MODE_LIBRARY BOTH)
set(CMAKE_FIND_ROOT_PATH_MODE_INCLUDE BOTH)
set(CMAKE_FIND_ROOT_PATH_MODE_PACKAGE BOTH)
# Never the host's x86-64 .pc files.
set(ENV{PKG_CONFIG_LIBDIR} ${_psfcam_pc_libdir})
unset(ENV{PKG_CONFIG_PATH})

# qemu-user's -L root resolves the dynamic loader and, through it, the target's libraries.
find_program(PSFCAM_QEMU_AARCH64 NAMES qemu-aarch64-static qemu-aarch64)
if(PSFCAM_QEMU_AARCH64)
  set(CMAKE_CROSSCOMPILING_EMULATOR ${PSFCAM_QEMU_AARCH64} -L ${_psfcam_qemu_root})
endif()
