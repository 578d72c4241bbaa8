# arm2dof_mpc: `make demo` and `make test` set everything up on a fresh machine.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
CONFIG ?= config/default.yaml
RUN    := runs/$(shell date +%Y%m%d-%H%M%S)

.PHONY: venv demo test bench clean

venv: $(STAMP)

# Re-install only when the pins or the package metadata change (quick when nothing did).
$(STAMP): requirements.txt setup.py setup.cfg package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

# For now the paper's open-loop solve with its plant replay; `arm2dof demo` (the ROS 2 run)
# replaces this line once it exists.
demo: venv
	$(VENV)/bin/arm2dof open-loop --config $(CONFIG) --out $(RUN) --replay

test: venv
	$(PY) -m pytest test

bench: venv
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) runs build install log *.egg-info
