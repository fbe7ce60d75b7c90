# Both targets create the virtual environment and install gapmap on first use.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench install clean settings

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	$(PY) -m gapmap warmup --quiet  # numba's kernels compiled for this CPU now, not in the first run
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/gapmap demo --out demo_out

test: $(STAMP)
	$(PY) -m pytest -n 2 tests

# gapmap/data/default.toml is generated from the declarations in gapmap/data/settings.toml
settings: $(STAMP)
	$(PY) -c "import gapmap._schema as s; print(s.write_toml())"

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) demo_out .pytest_cache
