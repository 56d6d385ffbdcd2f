# The two commands of the README: `make demo` and `make test`.
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup demo test bench

setup:
	@bash scripts/setup.sh

demo: setup
	$(BIN)/kpgen examples out/examples
	$(BIN)/kpgen select --mesh-dir out/examples -n 8 --vis --out out/keypoints

test: setup
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/python benchmarks/bench_select.py
