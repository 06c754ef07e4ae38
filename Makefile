# lightstage: set-up, demo, tests and benchmarks. Every target creates what it needs.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
OUT    := out
# the test suite runs on both cores; set JOBS=1 to run it serially
JOBS   ?= 2

.PHONY: venv browser demo test hostile bench schema clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	@touch $(STAMP)

demo: venv
	$(PY) -m lightstage_tools.demo --out $(OUT)/demo

# Debian's Chromium, for the relight tool's browser tests (tests/tools/test_view.py)
browser:
	command -v chromium >/dev/null || (apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y chromium)

test: venv browser
	$(PY) -m pytest -n $(JOBS) --durations=15 tests

hostile: venv browser
	$(PY) -m pytest -n $(JOBS) -m hostile tests

bench: venv browser
	$(PY) -m lightstage_tools.bench --out $(OUT)/bench

# regenerate the USD plugin (plugins/lightStage/) from schemas/schema.usda
schema: venv
	$(PY) -m lightstage_tools.genschema

clean:
	rm -rf $(OUT) .pytest_cache
	find lib -name '*.nbi' -delete -o -name '*.nbc' -delete
