# STVO-Map: `make demo` and `make test` work on a fresh machine (they set the environment up first).
VENV ?= .venv
PY := $(VENV)/bin/python
PYTEST_ARGS ?=

.PHONY: setup demo test bench clean

setup:
	@VENV=$(VENV) bash scripts/setup_env.sh

demo: setup
	@$(PY) -m stvo_map.cli demo --out outputs/demo

# pytest exit code 5 means "no tests collected": that is a failure, never a pass.
test: setup
	@$(PY) -m pytest $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing" >&2; exit 1; fi; exit $$rc

bench: setup
	@for b in scripts/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) outputs .pytest_cache
