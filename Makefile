# STVO-Map: `make demo` and `make test` work on a fresh machine (they set the environment up first).
VENV ?= .venv
PY := $(VENV)/bin/python
PYTEST_ARGS ?=
# pytest-xdist workers for `make test`: the CPU cores this process may use, at most 4 (each worker
# holds its own torch / Open3D / OpenCV state, ~1-2 GB at the suite's peak); 0 = one process.
# On the 2-core development machine, 2 workers ran the suite in 222 s against 340-358 s serially.
TEST_WORKERS ?= $(shell python3 -c "import os; n = len(os.sched_getaffinity(0)); print(min(n, 4) if n > 1 else 0)" 2>/dev/null || echo 0)

.PHONY: setup demo test bench clean

setup:
	@VENV=$(VENV) bash scripts/setup_env.sh

demo: setup
	@$(PY) -m stvo_map.cli demo --out outputs/demo

# pytest exit code 5 means "no tests collected": that is a failure, never a pass.
test: setup
	@$(PY) -m pytest -n $(TEST_WORKERS) $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing" >&2; exit 1; fi; exit $$rc

bench: setup
	@for b in scripts/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) outputs .pytest_cache
