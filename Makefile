# myohand — two commands on a fresh machine: `make run` (the console) and `make test` (everything).
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
WEB_STAMP := web/dist/.built
CHROMIUM ?= /usr/bin/chromium
export MYOHAND_CHROMIUM := $(CHROMIUM)

.PHONY: run test lint typecheck pytest contracts bench soak web deps chromium firmware avr-tools clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

deps: $(STAMP)

$(WEB_STAMP): web/package.json $(wildcard web/package-lock.json) $(shell find web/src -type f 2>/dev/null) web/build.mjs
	cd web && (npm ci --no-audit --no-fund || npm install --no-audit --no-fund)
	cd web && npm run build
	touch $(WEB_STAMP)

web: $(WEB_STAMP)

# Debian's Chromium drives the browser tests (never `playwright install`).
chromium:
	@test -x $(CHROMIUM) || { echo "installing Debian's chromium"; apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; }

# The reference firmware (gcc-avr, avr-libc) and its simulated board (simavr, libsimavr-dev,
# libelf-dev): Debian packages, installed here when missing, as chromium is.
AVR_PACKAGES := gcc-avr avr-libc simavr libsimavr-dev libelf-dev
avr-tools:
	@missing=$$(for p in $(AVR_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [[ -n "$$missing" ]]; then echo "installing Debian's" $$missing; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; fi

# -Werror build for the ATmega328P, size against the budget, the simulated board's shim.
firmware: avr-tools
	$(MAKE) --no-print-directory -C firmware avr size sim

run: deps web
	$(BIN)/myohand serve

lint: deps
	$(BIN)/ruff check controller server firmware tests bench
	$(BIN)/ruff format --check controller server firmware tests bench

typecheck: deps
	$(BIN)/mypy

pytest: deps web chromium firmware
	$(BIN)/pytest -q -p no:cacheprovider

contracts: deps web
	@for c in ../shared/checks/contract-*; do [[ -f $$c ]] && bash $$c || exit 1; done

test: lint typecheck firmware pytest
	@if [[ -d ../shared/checks ]]; then $(MAKE) --no-print-directory contracts; fi

bench: deps firmware
	$(BIN)/python -m bench

soak: deps
	$(BIN)/python -m bench.soak

clean:
	rm -rf $(VENV) web/dist web/node_modules .mypy_cache .ruff_cache
