# The two commands a user needs: `make demo` and `make test`. Every target sets up what is
# missing first (apt packages, .venv, pinned pip packages, catkin build); setup is idempotent.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
ROSENV := source catkin_ws/devel/setup.bash &&

.PHONY: setup test lint pytest bench sim demo train clean fuzz soak

setup:
	@bash tools/setup.sh

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/vermin --no-tips --violations -t=3.8- --eval-annotations --backport dataclasses \
	    box2d_sim/src box2d_sim/scripts drl_local_planner/src drl_local_planner/scripts

pytest: setup
	$(ROSENV) $(PY) -m pytest tests

test: lint pytest

bench: setup
	$(ROSENV) $(PY) -m tests.benchmarks

# Hypothesis on every subscribed topic and service of sim_node, costmap_node and planner_node
# through a real master: FUZZ_EXAMPLES per input (`make test` runs a few of each).
FUZZ_EXAMPLES ?= 500
fuzz: setup
	$(ROSENV) FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) $(PY) -m pytest tests/test_fuzz.py

# 2,000 goals through the whole graph (default world, its people), every node measured while
# it drives (RSS, latency, commands); hours, so not in `make test`. Options in ARGS, e.g.
# `make soak ARGS="--goals 200 --record docs/soak/NAME.json"`.
soak: setup
	$(ROSENV) $(PY) tools/soak.py $(ARGS)

# Runs the simulator alone on the shipped default world (free-run, real time) with its own
# master; watch it with `rostopic hz /scan` in another shell.
sim: setup
	@bash tools/run_sim.sh $(ARGS)

# The whole graph headless with its own master: simulator, costmap, DRL planner, rosbag, a goal
# tour; writes output/bringup-*/ (run.bag, metrics.json, trajectory.png, node logs).
# Options go in ARGS, e.g. `make demo ARGS="--planner dwa --goals '2,1 4,2'"`.
demo: setup
	$(ROSENV) rosrun drl_local_planner bringup $(ARGS)

# Curricular D3QN on the CPU config (resume a killed run with ARGS=--resume).
train: setup
	$(ROSENV) $(PY) -m training train training/configs/cpu.yaml $(ARGS)

clean:
	rm -rf catkin_ws/build catkin_ws/devel
