# psfcam: `make demo` and `make test` do all the setup on a fresh Debian 12 machine.
.PHONY: all deps build demo test test-asan test-tsan fuzz bench eval clean format

JOBS ?= $(shell nproc)
# Compiler cache when installed: paths are made relative to the checkout so any clone shares it.
export PSFCAM_CCACHE := $(shell command -v ccache 2>/dev/null)
export CCACHE_BASEDIR := $(CURDIR)
export CCACHE_NOHASHDIR := 1
export CCACHE_MAXSIZE := 5G
FUZZ_SECONDS ?= 60
# Unit suites run under ASan+UBSan in CI: the daemon core, its I/O and protocol, optics and the
# hardware backends (the numerical pipeline suites run in the default build only, to keep CI short).
ASAN_UNITS = unit_proto unit_config unit_daemon unit_imageio unit_optics unit_drivers_hw
# Unit suites run under ThreadSanitizer: the daemon core and the protocol.
TSAN_UNITS = unit_proto unit_daemon

all: build

deps:
	@scripts/install-deps.sh

build: deps
	cmake --preset default
	cmake --build --preset default -j $(JOBS)

demo: build
	scripts/demo.sh build/default

# Under CI (CI=true) the unit tests also run under ASan+UBSan and each fuzzer runs FUZZ_SECONDS.
test: build
	ctest --preset default
ifeq ($(CI),true)
	$(MAKE) test-asan fuzz
endif

test-asan: deps
	cmake --preset asan
	cmake --build --preset asan -j $(JOBS) --target $(ASAN_UNITS)
	ctest --preset asan

test-tsan: deps
	cmake --preset tsan
	cmake --build --preset tsan -j $(JOBS) --target $(TSAN_UNITS)
	ctest --preset tsan

fuzz: deps
	cmake --preset fuzz
	cmake --build --preset fuzz -j $(JOBS) --target fuzz_protocol fuzz_config fuzz_structured
	scripts/run-fuzzers.sh build/fuzz $(FUZZ_SECONDS)

bench: deps
	cmake --preset release
	cmake --build --preset release -j $(JOBS)
	bench/run.sh build/release

# The independent evaluation on scenes from real photographs (eval/README.md): minutes, not in `make test`.
eval: build
	/usr/bin/python3 eval/run_eval.py --psfcam build/default/tools/psfcam $(EVAL_ARGS)

format:
	git ls-files '*.cpp' '*.hpp' | xargs clang-format -i

clean:
	rm -rf build
