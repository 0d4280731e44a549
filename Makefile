# The two commands of the README: `make demo` and `make test`. Both set up .venv first.
VENV ?= .venv
PY := $(VENV)/bin/python
OMNIPQ := $(VENV)/bin/omnipq
PYTEST := $(VENV)/bin/pytest

.PHONY: setup demo test test-fast lint bench clean

setup:
	@VENV=$(VENV) bash scripts/setup.sh

# Train the small model on the embedded synthetic rooms, evaluate, print P/R/F1.
demo: setup
	@bash scripts/demo.sh

# Everything CI runs: lint, the fast suite, then the slow and the Ray/S3 integration tests.
# pytest exits 5 when a selection collects nothing; that is not a failure here.
# The slow suite prints its 15 slowest tests: where CI's minutes go (it must stay under 30).
test: setup
	@$(VENV)/bin/ruff check -q omnipq tests benchmarks && $(VENV)/bin/ruff format -q --check omnipq tests benchmarks
	@$(PYTEST) -q -m "not slow and not ray" ; rc=$$?; [ $$rc -eq 5 ] && rc=0; [ $$rc -eq 0 ] || exit $$rc
	@$(PYTEST) -q -m "slow or ray" --durations=15 ; rc=$$?; [ $$rc -eq 5 ] && rc=0; exit $$rc

test-fast: setup
	@$(PYTEST) -q -m "not slow and not ray" ; rc=$$?; [ $$rc -eq 5 ] && rc=0; exit $$rc

lint: setup
	@$(VENV)/bin/ruff check omnipq tests benchmarks && $(VENV)/bin/ruff format --check omnipq tests benchmarks

clean:
	rm -rf runs/demo .pytest_cache
