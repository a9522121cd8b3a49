# Two commands for a newcomer: `make demo` and `make test`. Each creates .venv and
# installs the project when needed.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test test-all bench regress soak clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/lustwin demo --out demo_out

test: $(STAMP)
	$(BIN)/ruff check twin algorithms scenarios tests examples
	$(BIN)/python -m pytest -q -n 2
	$(BIN)/lustwin demo --quick --out .cache/demo_smoke

test-all: $(STAMP)
	$(BIN)/pip install --quiet -e '.[test,ray]'
	$(BIN)/ruff check twin algorithms scenarios tests examples
	$(BIN)/python -m pytest -q -n 2 -m ''
	$(BIN)/lustwin regress
	$(BIN)/lustwin demo --out .cache/demo_full

bench: $(STAMP)
	$(BIN)/lustwin bench sim --json
	$(BIN)/lustwin bench lup --json

regress: $(STAMP)
	$(BIN)/lustwin regress

soak: $(STAMP)
	$(BIN)/lustwin soak --quick

clean:
	rm -rf $(VENV) .cache demo_out
