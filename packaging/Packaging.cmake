# The Debian package (CPack DEB) and the install rules it is made from; included at the end of the
# top-level CMakeLists.txt. `make package` builds psfcamd and psfcam and runs cpack in build/default
# (packaging/README.md says why CPack and why that build).
include(GNUInstallDirs)

set(PSFCAM_PKG_DIR ${PROJECT_SOURCE_DIR}/packaging)
# Relative destinations land under CPACK_PACKAGING_INSTALL_PREFIX (/usr) in the package.
set(PSFCAM_PACKAGE_PREFIX /usr)
set(PSFCAM_SHARE ${PSFCAM_PACKAGE_PREFIX}/share/psfcam)

install(TARGETS psfcamd psfcam RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})

# Rig profiles (the shipped ones and the simulator's), the aperture bank and the reference charts.
file(GLOB PSFCAM_RIG_FILES ${PROJECT_SOURCE_DIR}/config/rigs/*.json ${PROJECT_SOURCE_DIR}/sim/rigs/*.json)
install(FILES ${PSFCAM_RIG_FILES} DESTINATION ${CMAKE_INSTALL_DATADIR}/psfcam/rigs)
install(DIRECTORY ${PROJECT_SOURCE_DIR}/config/apertures/ DESTINATION ${CMAKE_INSTALL_DATADIR}/psfcam/apertures)
# The viewer's reference charts (docs/results/charts.json), as web/CMakeLists.txt lays them out in
# the build; psfcamd and `psfcam view` find them at <exe>/../share/psfcam/charts.
install(FILES ${PSFCAM_CHART_FILES} DESTINATION ${CMAKE_INSTALL_DATADIR}/psfcam/charts)
install(FILES ${PROJECT_SOURCE_DIR}/config/schema/psfcamd.schema.json ${PROJECT_SOURCE_DIR}/config/schema/rig.schema.json
        DESTINATION ${CMAKE_INSTALL_DATADIR}/psfcam/schema)

# The default daemon config: the shipped one with its rig and aperture bank under /usr/share/psfcam.
set_property(DIRECTORY ${PROJECT_SOURCE_DIR} APPEND PROPERTY CMAKE_CONFIGURE_DEPENDS
             ${PROJECT_SOURCE_DIR}/config/psfcamd.json)
file(READ ${PROJECT_SOURCE_DIR}/config/psfcamd.json PSFCAM_PKG_CONFIG)
string(REGEX REPLACE "\"rig\": \"rigs/([^\"]+)\""
       "\"rig\": \"${PSFCAM_SHARE}/rigs/\\1\",\n  \"aperture_bank\": \"${PSFCAM_SHARE}/apertures\""
       PSFCAM_PKG_CONFIG "${PSFCAM_PKG_CONFIG}")
string(JSON PSFCAM_PKG_RIG ERROR_VARIABLE PSFCAM_PKG_ERR GET "${PSFCAM_PKG_CONFIG}" rig)
if(NOT PSFCAM_PKG_RIG MATCHES "^${PSFCAM_SHARE}/rigs/")
  message(FATAL_ERROR "config/psfcamd.json: expected \"rig\": \"rigs/<profile>.json\" to rewrite for the package")
endif()
file(CONFIGURE OUTPUT ${PROJECT_BINARY_DIR}/packaging/psfcamd.json CONTENT "${PSFCAM_PKG_CONFIG}" @ONLY)
install(FILES ${PROJECT_BINARY_DIR}/packaging/psfcamd.json DESTINATION /etc/psfcamd)

# systemd units, the service user and its folders. The udev rules give group psfcam the rig's
# devices: they are shipped for the administrator to install, never made active by the package.
install(FILES ${PROJECT_SOURCE_DIR}/systemd/psfcamd.service ${PROJECT_SOURCE_DIR}/systemd/psfcamd.socket
        DESTINATION /lib/systemd/system)
install(FILES ${PROJECT_SOURCE_DIR}/systemd/psfcam.sysusers.conf DESTINATION lib/sysusers.d RENAME psfcam.conf)
install(FILES ${PROJECT_SOURCE_DIR}/systemd/psfcam.tmpfiles.conf DESTINATION lib/tmpfiles.d RENAME psfcam.conf)
install(FILES ${PROJECT_SOURCE_DIR}/systemd/60-psfcam.rules DESTINATION ${CMAKE_INSTALL_DATADIR}/psfcam/udev)

# Documentation: copyright, changelog (gzip -9n, as Debian wants), the protocol the unit points at.
set(PSFCAM_DOC ${CMAKE_INSTALL_DATADIR}/doc/psfcam)
configure_file(${PSFCAM_PKG_DIR}/changelog.in ${PROJECT_BINARY_DIR}/packaging/changelog @ONLY)
execute_process(COMMAND gzip -9nc ${PROJECT_BINARY_DIR}/packaging/changelog
                OUTPUT_FILE ${PROJECT_BINARY_DIR}/packaging/changelog.gz COMMAND_ERROR_IS_FATAL ANY)
install(FILES ${PSFCAM_PKG_DIR}/copyright ${PROJECT_BINARY_DIR}/packaging/changelog.gz ${PROJECT_SOURCE_DIR}/docs/protocol.md
        ${PROJECT_SOURCE_DIR}/docs/deployment.md DESTINATION ${PSFCAM_DOC})

set(CPACK_GENERATOR DEB)
set(CPACK_PACKAGE_NAME psfcam)
set(CPACK_PACKAGE_VERSION ${PROJECT_VERSION})
set(CPACK_PACKAGING_INSTALL_PREFIX ${PSFCAM_PACKAGE_PREFIX})
set(CPACK_PACKAGE_CONTACT "psfcam maintainers <maintainers@users.noreply.psfcam.example>"
    CACHE STRING "Maintainer field of the Debian package")
set(CPACK_PACKAGE_DESCRIPTION_SUMMARY "PSF-engineered computational camera daemon and client")
set(CPACK_DEBIAN_PACKAGE_DESCRIPTION "psfcamd runs a camera rig (sensor, focus actuator, programmable
 aperture, diffuser): it captures focal sweeps, coded-aperture pairs and
 diffusion pairs, and computes all-in-focus images and depth maps on the
 device. psfcam drives it from a shell and runs every pipeline offline on
 stored sessions.")
set(CPACK_DEBIAN_FILE_NAME DEB-DEFAULT)
set(CPACK_DEBIAN_PACKAGE_SECTION science)
set(CPACK_DEBIAN_PACKAGE_PRIORITY optional)
set(CPACK_DEBIAN_PACKAGE_SHLIBDEPS ON)
set(CPACK_DEBIAN_PACKAGE_DEPENDS "systemd")
set(CPACK_STRIP_FILES ON)
set(CPACK_DEBIAN_PACKAGE_CONTROL_STRICT_PERMISSION ON)
set(CPACK_DEBIAN_PACKAGE_CONTROL_EXTRA ${PSFCAM_PKG_DIR}/debian/conffiles ${PSFCAM_PKG_DIR}/debian/postinst
    ${PSFCAM_PKG_DIR}/debian/prerm ${PSFCAM_PKG_DIR}/debian/postrm)
set(CPACK_SOURCE_GENERATOR "")
include(CPack)
