# Two commands (see README): `make demo` and `make test`. Both set up .venv first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: demo experiment test lint setup browser

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[sim,dashboard,experiments,test]'
	touch $(STAMP)

# The main job: the live demo (service + simulated vehicle + dashboard on 127.0.0.1:8080).
demo: $(STAMP)
	$(BIN)/wecs-demo

# The paper's comparison on the built-in scenarios (step, curve), in simulated time, in
# the paper's structure (heading loop only; docs/guidance.md).
experiment: $(STAMP)
	$(BIN)/wecs-experiment --paper-structure --out out

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy wecs_service vehicle_sim wecs_experiments dashboard
	$(BIN)/lint-imports --no-cache

# Debian's chromium for the browser test (tests/test_browser.py); Playwright never downloads
# a browser of its own.
browser:
	command -v chromium || (apt-get update && apt-get install -y chromium)

# The whole test suite (what CI runs through .ci/run).
test: lint browser
	$(BIN)/pytest
