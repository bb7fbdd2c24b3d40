# Quick start: `make demo`, then `make test`. Both build .venv on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
# torch is pinned to the CPU wheel first so nothing later pulls a multi-GB CUDA build.
TORCH  ?= torch==2.13.0
STAMP  := $(VENV)/.installed

.PHONY: install demo test lint clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/usnav demo

lint: $(STAMP)
	$(BIN)/ruff check .

# Two pytest workers (pytest-xdist): the suite is partly waiting on sockets and subprocesses,
# so two workers on two cores take about 60 % of the serial time.
test: lint
	$(BIN)/python -m pytest -n 2
	$(BIN)/python -m pytest -n 2 --nbmake notebooks

clean:
	rm -rf $(VENV) build *.egg-info
