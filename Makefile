# Two commands on a fresh machine with Python 3.11:  `make demo`  and  `make test`.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin

.PHONY: demo test lint install browser clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Reinstall every time: a strict editable install links files, so new modules need it.
install: $(BIN)/python
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]' --config-settings editable_mode=strict

demo: install
	$(BIN)/focusd demo -o demo-out --overwrite

# The browser tests drive Debian's Chromium, the unit test runs systemd-analyze: install them
# where we may (CI runs as root). Under CI (CI set) a missing one fails the build, as the
# tests that need it then fail rather than skip.
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver) >/dev/null 2>&1 \
	      || { echo "make: could not install chromium"; [ -z "$$CI" ] || exit 1; }; \
	  else echo "make: chromium not installed (apt-get install chromium as root); the browser tests will be skipped"; \
	    [ -z "$$CI" ] || exit 1; fi; }
	@command -v systemd-analyze >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq systemd) >/dev/null 2>&1 \
	      || { echo "make: could not install systemd (systemd-analyze)"; [ -z "$$CI" ] || exit 1; }; \
	  else echo "make: systemd-analyze not installed (apt-get install systemd); its tests will be skipped"; \
	    [ -z "$$CI" ] || exit 1; fi; }

test: install browser
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n 2 --timeout=600 -q

lint: install
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info demo-out focusd-out
