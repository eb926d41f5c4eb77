# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# DDS stays on this machine; each entry point picks its own domain.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export MPLBACKEND := Agg

NODE_CLIENTS := test/node/node_modules/.package-lock.json

.PHONY: venv test test-quick lint typecheck demo bag bag-full bench clean node-clients

venv: $(STAMP)

# The npm Foxglove client the dashboard tests run through node, from test/node's lockfile.
node-clients: $(NODE_CLIENTS)

$(NODE_CLIENTS): test/node/package.json test/node/package-lock.json
	cd test/node && npm ci --no-audit --no-fund --silent

$(STAMP): requirements.txt constraints.txt setup.py setup.cfg
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "setuptools==68.1.2" "wheel==0.42.0"
	$(PY) -m pip install --quiet -r requirements.txt -c constraints.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation --use-pep517 -e .
	@touch $@

lint: venv
	$(VENV)/bin/ruff check npts_roll test bench

typecheck: venv
	$(VENV)/bin/mypy npts_roll

# The suite runs on TEST_WORKERS pytest-xdist workers, each in its own DDS domain (the base
# ROS_DOMAIN_ID plus the worker's index, test/conftest.py), a test module per worker at a time
# (--dist loadfile: a module's harness, nodes and bags are built once). Most tests wait on nodes,
# sockets and subprocesses, so more workers than cores pays (docs/benchmarks.md); TEST_WORKERS=0
# runs in one process.
TEST_WORKERS ?= 4
XDIST = -n $(TEST_WORKERS) --dist loadfile

# The quick tier: everything but the tests marked slow in test/conftest.py (nodes, browsers,
# clusters, builds), for the edit-test loop; `make test` and CI run the whole suite.
test-quick: lint typecheck
	ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-64} $(PY) -m pytest -q $(XDIST) -m "not slow" --durations=10

test: lint typecheck node-clients
	ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-61} $(PY) -m pytest -q $(XDIST) --durations=40

demo: venv
	rm -rf out/demo
	ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-62} $(VENV)/bin/npts-roll replay bags/arterial_small --offline --out out/demo
	@echo
	@echo "Report: out/demo/report.png   Summary: out/demo/summary.json"
	@echo "Replay it live through the node (two terminals):"
	@echo "  $(VENV)/bin/npts-roll node --ros-args -p imu_qos_reliability:=reliable"
	@echo "  $(VENV)/bin/npts-roll replay bags/arterial_small --topics /floor/imu"
	@echo "and watch it with: $(VENV)/bin/npts-roll monitor"
	@echo "or in a browser and Foxglove: $(VENV)/bin/npts-roll dashboard   (http://localhost:8080/, ws://localhost:8765)"

bench: venv
	ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-63} $(PY) bench/run_all.py $(BENCH_ARGS)

clean:
	rm -rf out build install log .pytest_cache .mypy_cache
	# numba caches key on their own file only: after editing a kernel another kernel calls, drop them
	find npts_roll -name "*.nbi" -delete -o -name "*.nbc" -delete

bag: venv
	rm -rf bags/arterial_small
	$(VENV)/bin/npts-roll make-bag bags/arterial_small --duration 60 --rate 500 --compression chunk --seed 1

bag-full: venv
	@test -d out/arterial_full || $(VENV)/bin/npts-roll make-bag out/arterial_full --duration 278 --rate 1000 --seed 1
