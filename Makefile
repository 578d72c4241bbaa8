# arm2dof_mpc: `make demo` and `make test` set everything up on a fresh machine.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
CONFIG ?= config/default.yaml
RUN    := runs/$(shell date +%Y%m%d-%H%M%S)

.PHONY: venv demo test durations bench docs clean

venv: $(STAMP)

# Re-install only when the pins or the package metadata change (quick when nothing did).
$(STAMP): requirements.txt setup.py setup.cfg package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

# The main job: sim_node, mpc_node and the recorder as real ROS 2 processes (shared-memory
# transport, localhost discovery, a private domain), 10 s of swing-up, then the summary,
# trajectory and figures from the bag.
demo: venv
	$(VENV)/bin/arm2dof demo --config $(CONFIG) --duration 10 --out $(RUN)

# The whole suite once, as a ROS 2 user runs it: `colcon build` of this package into a
# throw-away workspace, then `colcon test` there (the children are the executables colcon
# installed in install/arm2dof_mpc/lib/arm2dof_mpc); pytest's own summary line comes last.
COLCON := $(VENV)/bin/colcon
test: venv
	@ws=$$(mktemp -d /tmp/arm2dof_colcon.XXXXXX); \
	bases="--build-base $$ws/build --install-base $$ws/install"; \
	echo "colcon workspace $$ws"; \
	$(COLCON) --log-base $$ws/log build --paths . $$bases --event-handlers console_cohesion- \
	  || { rm -rf $$ws; exit 1; }; \
	$(COLCON) --log-base $$ws/log test --paths . $$bases --return-code-on-test-failure \
	  --event-handlers console_direct+ console_stderr- console_start_end- summary-; \
	rc=$$?; rm -rf $$ws; exit $$rc

# Where the suite's time goes: every test's setup, call and teardown time, slowest first
# (pytest --durations=0), then the wall time; on the workers test/conftest.py chooses
# (`make durations PYTEST_ARGS='-n 0'`: in one process).
PYTEST_ARGS ?=
durations: venv
	@start=$$(date +%s); uptime; \
	$(PY) -m pytest -q -p no:cacheprovider --durations=0 --durations-min=0 $(PYTEST_ARGS) test; \
	rc=$$?; echo "wall $$(( $$(date +%s) - start )) s"; uptime; exit $$rc

# The README's parameter reference and config/*.yaml (generated from arm2dof_mpc/config.py),
# and the figures in
# doc/ (angles, speeds, torques, solve time, snapshots, animation.gif) from a fresh 8 s ROS 2
# demo run; figures are never placed there by hand.
docs: venv
	$(PY) -m arm2dof_tools.readme
	$(PY) -m arm2dof_tools.configs
	$(VENV)/bin/arm2dof demo --config config/default.yaml --duration 8 --no-plots --out $(RUN)-docs
	$(VENV)/bin/arm2dof plot $(RUN)-docs --out doc --animate --title 'ROS 2 demo, far objects'

bench: venv
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) runs build install log *.egg-info
