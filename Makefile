# Two entry points: `make demo` and `make test`. Both create .venv on first use and are
# cheap afterwards (the install step is skipped while its stamp is newer than pyproject.toml).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint install clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# The CPU build of torch lies on the machine's disk; installing it first keeps pip from
	# fetching a multi-GB CUDA build for the project's torch range.
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[test]'
	# numba's compiled kernels into its on-disk cache once, so that no first worker waits a minute
	$(BIN)/python -m egcvmap_stream.worker.compiled
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/egcvmap demo --out demo-out

test: $(STAMP)
	$(BIN)/python -m pytest -q
	$(BIN)/lint-imports
	$(BIN)/ruff check egcvmap_stream workers replay tests bench experiments tools
	$(BIN)/mypy egcvmap_stream

lint: $(STAMP)
	$(BIN)/ruff check egcvmap_stream workers replay tests bench experiments tools
	$(BIN)/mypy egcvmap_stream

clean:
	rm -rf $(VENV) demo-out
