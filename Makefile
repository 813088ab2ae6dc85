# csisynth: the two set-up commands are `make demo` and `make test` (see README.md).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
MODEL  ?=
OUT    ?= out

.PHONY: venv generate demo lint test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

generate: $(STAMP)
	$(BIN)/csi generate $(MODEL)

demo: generate
	$(BIN)/csi simulate mls-scan --out $(OUT)/mls-scan.h5 --overwrite --plots $(OUT)/mls-scan

lint: $(STAMP)
	$(BIN)/ruff format --check .
	$(BIN)/ruff check .

test: generate lint
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q

bench: generate
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m csisynth.bench

clean:
	rm -rf $(OUT) build
	find generated -mindepth 1 -maxdepth 1 ! -name README.md -exec rm -rf {} +
