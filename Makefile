# Two entry points for a fresh clone: `make demo` and `make test`.
# Both create .venv and install this checkout into it; `make test` also makes sure Debian's
# chromium is there for the console's browser tests (Playwright drives it, it downloads no browser).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CHROMIUM := /usr/bin/chromium
SUDO := $(shell [ "$$(id -u)" = 0 ] || (command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null && echo sudo))
CAN_ROOT := $(shell [ "$$(id -u)" = 0 ] && echo yes || ( [ -n "$(SUDO)" ] && echo yes))

.PHONY: demo test install chromium clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

chromium:
ifeq ($(wildcard $(CHROMIUM)),)
ifeq ($(CAN_ROOT),yes)
	$(SUDO) apt-get update -qq
	$(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium
else
	@echo "make test needs $(CHROMIUM) for the console's browser tests: run 'sudo apt-get install chromium' (Debian) and try again" >&2
	@exit 1
endif
endif

demo: $(STAMP)
	$(BIN)/trackjam sitl config/scenarios/demo.toml --out runs/demo --force

# Two pytest workers: the integration tests spend most of their time waiting on real processes. Modules that bind
# the same port ranges share a group and run in turn on one worker (tests/conftest.py)
test: $(STAMP) chromium
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup

clean:
	rm -rf $(VENV) runs .pytest_cache
