# Two commands do everything on a fresh machine: `make demo` and `make test`.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export OMP_NUM_THREADS=1
export OPENBLAS_NUM_THREADS=1
export MKL_NUM_THREADS=1
export PYTHONUNBUFFERED=1

.PHONY: setup demo test test-fast bench screenshots clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[all]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/ferl up

test: $(STAMP)
	$(PY) -m pytest -q

# The inner loop: everything but the tests marked slow (end-to-end runs of whole systems).
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	$(PY) bench/feature_learning.py
	$(PY) bench/planner.py
	$(PY) bench/irl_planning.py
	$(PY) bench/stream.py
	$(PY) bench/codec.py

# The viewer as a person opens it: a short session of each scenario, every blueprint tab screenshotted
# in Rerun's web viewer (headless Chromium: apt-get install -y chromium) into docs/figures/.
screenshots: $(STAMP)
	$(PY) bench/screenshots.py --run
	$(PY) bench/screenshots.py --run --scenario online

clean:
	rm -rf $(VENV) .pytest_cache
