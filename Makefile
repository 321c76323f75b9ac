# Two commands do all the set-up on a fresh machine:
#   make demo   creates .venv, installs pestloc (core: NumPy, OpenCV, ONNX Runtime), runs the demo
#   make test   also installs the test and torch extras (torch==2.14.1 from local wheels), runs the suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

$(VENV)/.core: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e .
	touch $@

$(VENV)/.full: $(VENV)/.core
	$(BIN)/pip install -q -e '.[test,torch]'
	touch $@

.PHONY: install demo test bench clean
install: $(VENV)/.core

demo: $(VENV)/.core
	$(BIN)/pestloc demo

test: $(VENV)/.full
	$(BIN)/python -m pytest src tests -q

bench: $(VENV)/.full
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) demo_out
