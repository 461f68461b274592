# myohand — two commands on a fresh machine: `make run` (the console) and `make test` (everything).
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
WEB_STAMP := web/dist/.built
CHROMIUM ?= /usr/bin/chromium
export MYOHAND_CHROMIUM := $(CHROMIUM)

.PHONY: run test lint typecheck pytest contracts bench soak web deps chromium clean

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

run: deps web
	$(BIN)/myohand serve

lint: deps
	$(BIN)/ruff check controller server tests bench
	$(BIN)/ruff format --check controller server tests bench

typecheck: deps
	$(BIN)/mypy

pytest: deps web chromium
	$(BIN)/pytest -q -p no:cacheprovider

contracts: deps web
	@for c in ../shared/checks/contract-*; do [[ -f $$c ]] && bash $$c || exit 1; done

test: lint typecheck pytest
	@if [[ -d ../shared/checks ]]; then $(MAKE) --no-print-directory contracts; fi

bench: deps
	$(BIN)/python -m bench

soak: deps
	$(BIN)/python -m bench.soak

clean:
	rm -rf $(VENV) web/dist web/node_modules .mypy_cache .ruff_cache
