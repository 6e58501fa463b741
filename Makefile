# `make demo`, `make test`, `make bench`: each creates .venv on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: test test-slow demo bench clean browser

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

# Debian's chromium: the browser test of the evaluation page (tests/colonorm/test_html_report.py); needs apt and root
browser:
	@command -v chromium >/dev/null 2>&1 || (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null)

test: $(STAMP) browser
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

demo: $(STAMP)
	$(PY) -m simlab.demo --out out/demo

# The small size of every benchmark (about 6 hours on 2 CPU cores, 3.5 of them the 3-seed Table 1, about 1 the atlas; each script resumes where it stopped); results in benchmarks/results/
bench: $(STAMP)
	$(PY) benchmarks/render_speed.py --out benchmarks/results
	$(PY) benchmarks/dataset_speed.py --out benchmarks/results
	$(PY) benchmarks/denoise.py --out benchmarks/results
	$(PY) benchmarks/sensor_cost.py --out benchmarks/results
	$(PY) benchmarks/lightfield.py --out benchmarks/results
	$(PY) benchmarks/loader_speed.py --out benchmarks/results
	$(PY) benchmarks/normdepth_speed.py --out benchmarks/results --threads 1
	$(PY) benchmarks/nr_speed.py --out benchmarks/results
	$(PY) benchmarks/nr_spikes.py --out benchmarks/results
	$(PY) benchmarks/recon.py --out benchmarks/results
	$(PY) benchmarks/speed.py --out benchmarks/results
	$(PY) benchmarks/precision.py --out benchmarks/results
	$(PY) benchmarks/enface_vs_barrel.py --out benchmarks/results
	$(PY) benchmarks/mu_sweep.py --out benchmarks/results
	$(PY) benchmarks/assumptions.py --out benchmarks/results
	$(PY) benchmarks/normdepth_coupling.py --out benchmarks/results

clean:
	rm -rf $(VENV) out
