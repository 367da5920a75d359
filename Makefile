# The two commands a new user runs: `make run` and `make test`. Both set up everything first.
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.regiontx-installed
# Debian packages the stack needs: open3d links libusb-1.0 and libgomp; the console's
# browser test drives chromium; the I/O tests open our outputs in CloudCompare (headless).
APT_PACKAGES := libusb-1.0-0 libgomp1 chromium cloudcompare

.PHONY: setup apt run test lint format clean

setup: apt $(STAMP)

# apt-get runs only when a package is missing, so a second `make` is a fast no-op.
apt:
	@missing=""; for p in $(APT_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing; \
	fi

# torch is installed first and pinned: an unpinned torch pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[model,dev]'
	@touch $(STAMP)

run: setup
	$(BIN)/regiontx demo

lint: setup
	$(BIN)/ruff format --check .
	$(BIN)/ruff check .

format: setup
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

test: lint
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) data runs .pytest_cache .ruff_cache
