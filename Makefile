# Everything a fresh clone needs: `make demo` and `make test` create .venv on first use.
PYTHON ?= python3
PYTEST_ARGS ?=
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow bench fuzz mutation lint install clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	# torch first, pinned: a looser request makes pip fetch a multi-GB CUDA build.
	$(BIN)/pip install --disable-pip-version-check -q torch==2.13.0
	$(BIN)/pip install --disable-pip-version-check -q -e '.[dev]'
	# compile the numba kernels once, so the first demo or study does not wait for it
	$(BIN)/python -m studies.warmup
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/necrotherm demo

# pytest exits 5 when it selects no test: report it, but it is not a failure.
test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest selected no tests"; else exit $$rc; fi

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

bench: $(STAMP)
	$(BIN)/python -m pytest -q -s -m bench tests/bench -p no:cacheprovider

# Property tests and the command-line fuzzer for FUZZ_SECONDS (default 600): the parser
# properties run 20x their default cases, the CLI subcommands share the time budget.
# Prints the cases tried per test and every distinct broken contract.
FUZZ_SECONDS ?= 600
fuzz: $(STAMP)
	NECROTHERM_FUZZ_SECONDS=$(FUZZ_SECONDS) $(BIN)/python -m pytest -q tests/fuzz \
		-p no:cacheprovider -m 'not bench'

# Mutation testing (mutmut) of the modules listed under [tool.mutmut] in pyproject.toml,
# then the kill rate per module; fails below MUTATION_MIN percent killed. 20-30 min on
# 2 cores. Each run starts from an empty mutants/: mutmut 3.10's incremental rerun after a
# test file changed reported mutants as surviving that a fresh run kills.
MUTATION_JOBS ?= 2
MUTATION_MIN ?= 90
mutation: $(STAMP)
	rm -rf mutants
	NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 $(BIN)/mutmut run --max-children $(MUTATION_JOBS)
	$(BIN)/python tests/mutation/report.py --min $(MUTATION_MIN)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) build *.egg-info mutants
