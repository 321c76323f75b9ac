# Two commands do all the set-up on a fresh machine:
#   make demo   creates .venv, installs pestloc, runs the demo
#   make test   creates .venv, installs pestloc with test extras, runs the suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

$(BIN)/pestloc: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(BIN)/pestloc

.PHONY: install demo test bench clean
install: $(BIN)/pestloc

demo: install
	$(BIN)/pestloc demo

test: install
	$(BIN)/python -m pytest src tests -q

bench: install
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) demo_out
