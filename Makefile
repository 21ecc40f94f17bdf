# The two commands: `make demo` runs a simulated mission, `make test` runs every test.
# Both create .venv and install everything on a fresh clone.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench screenshot clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/racetree demo

test: $(STAMP)
	bash scripts/build_zenoh_bridge.sh   # zenohd + ros2dds plugin for the bridge tests; cached, once per machine
	bash scripts/deploy_test_deps.sh     # openssh-server + the car's wheels for the deploy tests; cached, once per machine
	bash scripts/install_chromium.sh     # Debian's chromium for the viewer's browser test; apt, once per machine
	$(BIN)/ruff check .
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

screenshot: $(STAMP)   # docs/viewer.png: racetree view over a simulated mission, in headless chromium
	bash scripts/install_chromium.sh
	$(BIN)/python scripts/viewer_screenshot.py docs/viewer.png

bench: $(STAMP)
	for b in bench/*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
