# Two entry points: `make demo` and `make test`. Both create or reuse .venv.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
STAMP := $(VENV)/.installed
OUT ?= demo_out

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/pixorjax demo --out $(OUT)

test: $(STAMP)
	$(VENV)/bin/ruff check pixorjax tests experiments
	$(VENV)/bin/lint-imports
	$(VENV)/bin/python -m pytest -n 2 --dist loadgroup -q

bench: $(STAMP)
	$(VENV)/bin/python experiments/bench_render.py

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache
