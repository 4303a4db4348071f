# Two commands on a fresh machine:
#   make demo   set up .venv and fly the main job (flights/yaw135.toml on the mock FCU, both laws)
#   make test   set up .venv and run the whole test suite
#   make lint   ruff over the tree, mypy over control/, vehicles/ and the flight plan
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

# The compiled kernels (offboard/native/*.c) are built by the install above; `make native` rebuilds
# them in place after editing a .c file (setup.py says what falls back without a compiler).
.PHONY: setup native demo test lint bench report reliability-doc px4-side-by-side clean

$(STAMP): pyproject.toml setup.py $(wildcard offboard/native/*.c)
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip "setuptools>=77"
	$(BIN)/pip install -q -e '.[test,grpc]'
	touch $(STAMP)

setup: $(STAMP)

native: $(STAMP)
	$(BIN)/python setup.py -q build_ext --inplace

# The main job: the 135 deg yaw experiment of section 6.3.3 on the mock FCU, once with each law.
demo: $(STAMP)
	$(BIN)/offboard fly flights/yaw135.toml --mock
	$(BIN)/offboard fly flights/yaw135.toml --mock --law geodesic

# `make test`: the suite on TEST_WORKERS pytest-xdist workers (6 on this 2-core machine: most tests
# wait on flights that run in real time), then the tests marked `serial` (they bound wall or CPU
# time: tests/conftest.py SERIAL) alone, collected from their own files only; both passes run, and
# make fails if either failed (none selected, pytest's 5, is no failure). Measured (docs/suite_speed.md,
# 2026-12-22, quiet inside the VM): the parallel pass 709 s on 4 workers (00:44), then 549 s on 6
# (01:02, one OpenBLAS thread per process), 486 s (01:19, the test modules' rewritten byte code
# written once) and 369 s (01:37); the serial pass 84-96 s. On 2026-12-21 3 workers left CPU idle and
# 5 beside two other sessions' suites only added load; with the suite's CPU cut, 6 keep the cores busy.
# TEST_WORKERS=0 and PX4_SITL_DIR set (the px4 tier: one PX4 instance at a time)
# run everything in one process, as before.
# `make test OFFBOARD_TEST_CPU=FILE` also appends each test's wall and CPU time (its own and its
# children's: the mocks and clients it ran), the worker and the end time to FILE, to rank the suite
# by CPU and by wall (tests/conftest.py, docs/suite_speed.md).
TEST_WORKERS ?= 6
ifneq ($(strip $(PX4_SITL_DIR)),)
override TEST_WORKERS := 0
endif
test: $(STAMP)
ifeq ($(strip $(TEST_WORKERS)),0)
	$(BIN)/python -m pytest -q
else
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup -m "not serial"; a=$$?; \
	$(BIN)/python -m pytest -q -m serial $$($(BIN)/python tests/conftest.py serial-files); b=$$?; \
	[ $$b -eq 5 ] && b=0; \
	[ $$a -eq 0 ] && [ $$b -eq 0 ]
endif

# ruff (pycodestyle, pyflakes, import sorting; line length 120) over the tree and mypy over the
# control law, the vehicles and the flight plan ([tool.ruff] / [tool.mypy] in pyproject.toml).
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy offboard/control offboard/vehicles offboard/flight/plan.py

bench: $(STAMP)
	$(BIN)/python -m bench

# Regenerates docs/results.md and docs/figures/results/ (about 4 minutes on 2 cores).
report: $(STAMP)
	$(BIN)/offboard report

# Reruns the tests that measure the figures of docs/reliability.md (37 tests, 52 with their
# parameters: 9-15 minutes on 2 loaded cores) and rewrites them there; the document is left as
# it was if a test fails or a figure is not measured.
reliability-doc: $(STAMP)
	$(BIN)/python tools/reliability_doc.py

# Flies every shipped flight with both laws on the mock and on genuine PX4 SITL (a user's build:
# make px4-side-by-side PX4_SITL_DIR=.../build/px4_sitl_default) and rewrites docs/px4_sitl.md's
# generated tables and rigid-body comparison (about 20 minutes on 2 cores).
px4-side-by-side: $(STAMP)
	@test -n "$(PX4_SITL_DIR)" || { echo "make px4-side-by-side: set PX4_SITL_DIR to a PX4 build (build/px4_sitl_default)"; exit 2; }
	$(BIN)/python -m offboard.sitl.side_by_side --px4-sitl "$(PX4_SITL_DIR)" --jobs 2

clean:
	rm -rf $(VENV) build *.egg-info
