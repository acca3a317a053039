# patchflow developer entry points. Every target does its own setup.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.patchflow-installed

.PHONY: setup system-deps demo test bench bench-quick clean

# Debian packages open3d needs (libusb) plus GL/OpenMP runtimes for slim images.
system-deps:
	@if command -v apt-get >/dev/null 2>&1; then \
	  if ! dpkg -s libusb-1.0-0 libgomp1 >/dev/null 2>&1; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 libgl1 libegl1 libgomp1; \
	  fi; \
	else echo "warning: no apt-get; install libusb-1.0 and libgomp yourself"; fi

$(STAMP): pyproject.toml
	$(MAKE) system-deps
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch pinned in the same command: the CPU build from the local wheel cache. Unpinned, or
	# pinned in an earlier command, pip 26 takes the newest torch the range admits once it
	# installs the project with an extra (".[test]"): a CUDA build of several GB.
	$(BIN)/python -m pip install -q -e ".[test]" "torch==2.13.0"
	touch $(STAMP)

setup: $(STAMP)

# One real reconstruction in local mode on the embedded synthetic scene.
demo: setup
	$(BIN)/patchflow demo --out outputs/demo

# Two pytest workers (pytest-xdist), one test file per worker at a time (--dist loadfile: a
# module's fixtures, e.g. its Ray cluster or server, are set up once); TEST_WORKERS=0 runs in
# one process. Every test makes its own Ray / server / store, so the two never share state.
TEST_WORKERS ?= 2
test: setup
	$(BIN)/python -m pytest -v --durations=15 -n $(TEST_WORKERS) --dist loadfile tests

bench-quick: setup
	$(BIN)/python benchmarks/report.py --quick

bench: setup
	$(BIN)/python benchmarks/report.py

clean:
	rm -rf $(VENV) outputs
