# ebike-abs: the two set-up commands are `make demo` and `make test`; everything else is optional.
SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := demo

PYTHON ?= python3
VENV ?= $(CURDIR)/.venv
# DDS discovery stays on loopback for every process started from here.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export PYTHONDONTWRITEBYTECODE := 1

SOURCE_VENV := source $(VENV)/local_setup.bash
# colcon's setup scripts read unset variables: source them without -u
SOURCE_WS := set +u && source $(CURDIR)/install/setup.bash && set -u
PACKAGE_FILES := $(shell find src config -type f -not -path '*/__pycache__/*' 2>/dev/null)
# the main job, where `ros2 run ebike_abs_tuner braking_test` finds it
BRAKING_TEST := $(CURDIR)/install/ebike_abs_tuner/lib/ebike_abs_tuner/braking_test
# (git keeps no empty directory: a fresh clone may have no bench/ yet)
LINT_PATHS := $(wildcard src test bench)

DEMO_ARGS ?=
PYTEST_ARGS ?=
# pytest-xdist workers (0: one process); a worker takes whole test files, so a module's fixtures
# (a recorded episode, a braking_test run) are made once
TEST_WORKERS ?= 2

.PHONY: demo test setup build lint format bench shell clean distclean

setup: $(VENV)/.requirements.sha256

$(VENV)/.requirements.sha256: requirements/workspace.txt requirements/constraints.txt \
		tools/bootstrap_venv.sh tools/check_prerequisites.sh
	PYTHON=$(PYTHON) tools/bootstrap_venv.sh $(VENV)

build: install/.built

install/.built: $(VENV)/.requirements.sha256 $(PACKAGE_FILES)
	$(SOURCE_VENV) && colcon build --symlink-install --event-handlers console_direct- summary+ \
	  --cmake-args -DBUILD_TESTING=OFF -Wno-dev
	touch $@

demo: build
	@if [ -x $(BRAKING_TEST) ]; then \
	  $(SOURCE_WS) && $(BRAKING_TEST) $(DEMO_ARGS); \
	else \
	  echo "[demo] The main job (ebike_abs_tuner braking_test) is not built yet:"; \
	  echo "[demo] $(BRAKING_TEST) does not exist. Running the interface tests instead."; \
	  $(SOURCE_WS) && python -m pytest test/test_interfaces.py -q; \
	fi

# pytest's exit code is make's: any failure, and "no tests collected" (5), fail the run
test: build
	$(SOURCE_WS) && python -m pytest -n $(TEST_WORKERS) --dist loadfile $(PYTEST_ARGS)

lint: $(VENV)/.requirements.sha256
	$(SOURCE_VENV) && ruff check $(LINT_PATHS) && ruff format --check $(LINT_PATHS)

format: $(VENV)/.requirements.sha256
	$(SOURCE_VENV) && ruff format $(LINT_PATHS) && ruff check --fix $(LINT_PATHS)

# every bench/*.py but bench/bare_*.py (bare rclpy nodes that the benchmarks start themselves)
bench: build
	$(SOURCE_WS) && shopt -s nullglob && for b in bench/*.py; do \
	  case "$$b" in bench/bare_*) ;; *) python "$$b";; esac; done

shell: build
	$(SOURCE_WS) && PS1='(ebike-abs) \w$$ ' bash --norc -i

clean:
	rm -rf build install log

distclean: clean
	rm -rf $(VENV) runs
