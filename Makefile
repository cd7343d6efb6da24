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
SOURCE_WS := source $(CURDIR)/install/setup.bash
PACKAGE_FILES := $(shell find src config -type f -not -path '*/__pycache__/*' 2>/dev/null)

DEMO_ARGS ?=
PYTEST_ARGS ?=

.PHONY: demo test setup build lint format bench shell clean distclean

setup: $(VENV)/.requirements.sha256

$(VENV)/.requirements.sha256: requirements/workspace.txt requirements/constraints.txt tools/bootstrap_venv.sh
	PYTHON=$(PYTHON) tools/bootstrap_venv.sh $(VENV)

build: install/.built

install/.built: $(VENV)/.requirements.sha256 $(PACKAGE_FILES)
	$(SOURCE_VENV) && colcon build --symlink-install --event-handlers console_direct- summary+ \
	  --cmake-args -DBUILD_TESTING=OFF -Wno-dev
	touch $@

demo: build
	$(SOURCE_WS) && ebike_abs_demo $(DEMO_ARGS)

test: build
	$(SOURCE_WS) && ruff check src test bench && python -m pytest test $(PYTEST_ARGS)

lint: $(VENV)/.requirements.sha256
	$(SOURCE_VENV) && ruff check src test bench && ruff format --check src test bench

format: $(VENV)/.requirements.sha256
	$(SOURCE_VENV) && ruff format src test bench && ruff check --fix src test bench

bench: build
	$(SOURCE_WS) && for b in bench/*.py; do python "$$b"; done

shell: build
	$(SOURCE_WS) && PS1='(ebike-abs) \w$$ ' bash --norc -i

clean:
	rm -rf build install log

distclean: clean
	rm -rf $(VENV) runs
