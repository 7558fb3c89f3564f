# psfcam: `make demo` and `make test` do all the setup on a fresh Debian 12 machine.
.PHONY: all deps configure build demo demo-run test test-run test-asan test-tsan fuzz bench eval calibrate breakdown charts scaling package \
	cross-arm64 clean format format-check tidy function-size

JOBS ?= $(shell nproc)
# Compiler cache when installed: paths are made relative to the checkout so any clone shares it.
# It is looked up when a recipe runs, after `deps` has installed it (a parse-time lookup would miss
# it on a fresh machine, and the next run would then rebuild everything with a new launcher).
CMAKE_CONFIGURE = PSFCAM_CCACHE="$$(command -v ccache || true)" cmake --preset
export CCACHE_BASEDIR := $(CURDIR)
export CCACHE_NOHASHDIR := 1
export CCACHE_MAXSIZE := 5G
FUZZ_SECONDS ?= 60
# Unit suites run under ASan+UBSan in CI: the daemon core, its I/O and protocol, optics and the
# hardware backends and the viewer's HTTP server (the numerical pipeline suites run in the default
# build only, to keep CI short).
ASAN_UNITS = unit_proto unit_config unit_daemon unit_imageio unit_optics unit_drivers_hw unit_web
# Under ThreadSanitizer: the daemon's and the protocol's unit suites, the HTTP server's own tests
# (unit_web's session views decode images through OpenCV, whose GDAL plugin TSan reports a
# lock-order cycle in, single-threaded and inside GDAL), and psfcamd for the system tests the tsan
# test preset selects (the concurrency stress test among them).
TSAN_TARGETS = unit_proto unit_daemon unit_web psfcamd

all: build

deps:
	@scripts/install-deps.sh

# Prints how long a make target took, counting its setup (deps, configure, build).
TIMED = start=$$(date +%s); $(MAKE) --no-print-directory $(1); rc=$$?; \
	t=$$(( $$(date +%s) - start )); echo "make $(2): $$(( t / 60 )) min $$(( t % 60 )) s (exit $$rc)"; exit $$rc

configure: deps
	$(CMAKE_CONFIGURE) default

build: configure
	cmake --build --preset default -j $(JOBS)

# The demo builds only what it runs: the daemon and the client.
demo:
	@$(call TIMED,demo-run,demo)

demo-run: configure
	cmake --build --preset default -j $(JOBS) --target psfcamd psfcam
	scripts/demo.sh build/default

# Under CI (CI=true) every tracked C++ file is also checked against the house style (format-check),
# no function outside the tests and benchmarks may be longer than 80 lines (function-size),
# the unit tests run under ASan+UBSan, the daemon's under TSan, and each fuzzer runs FUZZ_SECONDS.
test:
	@$(call TIMED,test-run,test)

test-run: build
	ctest --preset default
ifeq ($(CI),true)
	$(MAKE) format-check function-size test-asan test-tsan fuzz
endif

test-asan: deps
	$(CMAKE_CONFIGURE) asan
	cmake --build --preset asan -j $(JOBS) --target $(ASAN_UNITS)
	ctest --preset asan

test-tsan: deps
	$(CMAKE_CONFIGURE) tsan
	cmake --build --preset tsan -j $(JOBS) --target $(TSAN_TARGETS)
	ctest --preset tsan

fuzz: deps
	$(CMAKE_CONFIGURE) fuzz
	cmake --build --preset fuzz -j $(JOBS) --target fuzz_protocol fuzz_config fuzz_structured
	scripts/run-fuzzers.sh build/fuzz $(FUZZ_SECONDS)

bench: deps
	$(CMAKE_CONFIGURE) release
	cmake --build --preset release -j $(JOBS)
	bench/run.sh build/release

# The independent evaluation on scenes from real photographs (eval/README.md): minutes, not in `make test`.
eval: build
	/usr/bin/python3 eval/run_eval.py --psfcam build/default/tools/psfcam $(EVAL_ARGS)
# The confidence calibration of every mode, fitted on simulated sessions (eval/calibrate.py), written
# into pipeline/src/common/confidence_calibration.cpp. Minutes, not in `make test`.
calibrate: build
	/usr/bin/python3 eval/calibrate.py --psfcam build/default/tools/psfcam --write --json build/calibrate/fit.json $(CALIBRATE_ARGS)
# Where each method breaks: one suite scene per method, one factor pushed at a time, then noise ×
# contrast (eval/breakdown.py): docs/results/breakdown/. Minutes, not in `make test`.
breakdown: build
	/usr/bin/python3 eval/breakdown.py --psfcam build/default/tools/psfcam $(BREAKDOWN_ARGS)
# Speed against accuracy on the independent suite's scenes, each mode's configurations and presets
# (eval/frontier.py): docs/results/frontier/. Minutes, not in `make test`.
# Then the time each data-driven model-order decision saves against the accuracy it keeps
# (eval/model_order.py): docs/results/model_order/.
charts: build
	/usr/bin/python3 eval/frontier.py --psfcam build/default/tools/psfcam $(CHARTS_ARGS)
	/usr/bin/python3 eval/model_order.py --psfcam build/default/tools/psfcam $(MODEL_ORDER_ARGS)
# Cost against work: time and peak RSS of `psfcam process <mode>` against the frame count and the
# megapixels, per stage, with the fitted exponents (bench/scaling.py): docs/results/scaling/.
# 10-15 minutes on 2 cores, not in `make bench`.
scaling: deps
	$(CMAKE_CONFIGURE) release
	cmake --build --preset release -j $(JOBS) --target psfcam
	/usr/bin/python3 bench/scaling.py build/release $(SCALING_ARGS)
# The Debian package, from the default build's psfcamd and psfcam (packaging/README.md).
package: configure
	cmake --build --preset default -j $(JOBS) --target psfcamd psfcam
	cd build/default && cpack -G DEB -B $(CURDIR)/build/package
	@ls build/package/psfcam_*.deb

# The arm64 (aarch64) cross build: psfcamd, psfcam and the unit suites, run under qemu-user, with the
# binaries' sizes and the daemon's start-up time (docs/hardware.md "arm64 cross build"). Tens of
# minutes on two cores: on demand, not part of `make test`.
cross-arm64:
	JOBS=$(JOBS) scripts/cross-arm64.sh

# Rewrites every tracked C++ file in the house style (.clang-format).
format: deps
	git ls-files '*.cpp' '*.hpp' | xargs clang-format -i

# Fails when a tracked C++ file differs from the house style (.clang-format); changes nothing.
format-check: deps
	git ls-files '*.cpp' '*.hpp' | xargs clang-format --dry-run --Werror

# Fails when a function outside tests and benchmarks is longer than 80 lines (a few minutes).
function-size: configure
	JOBS=$(JOBS) scripts/function-size.sh

# clang-tidy (.clang-tidy) over the daemon's sources, from the default build's compile commands.
# Minutes on two cores: on demand, not part of `make test`.
tidy: configure
	git ls-files 'daemon/src/*.cpp' 'daemon/src/sync/*.cpp' | \
		xargs -P $(JOBS) -n 4 clang-tidy -p build/default --quiet --warnings-as-errors='*'

clean:
	rm -rf build
