# Two commands on a fresh machine:
#   make demo   set up .venv and fly the main job (flights/yaw135.toml on the mock FCU, both laws)
#   make test   set up .venv and run the whole test suite
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: setup demo test bench report reliability-doc clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

# The main job: the 135 deg yaw experiment of section 6.3.3 on the mock FCU, once with each law.
demo: $(STAMP)
	$(BIN)/offboard fly flights/yaw135.toml --mock
	$(BIN)/offboard fly flights/yaw135.toml --mock --law geodesic

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python -m bench

# Regenerates docs/results.md and docs/figures/results/ (about 4 minutes on 2 cores).
report: $(STAMP)
	$(BIN)/offboard report

# Reruns the tests that measure the figures of docs/reliability.md (34 tests: 12-15 minutes on 2
# loaded cores) and rewrites them there; the document is left as it was if a test fails or a
# figure is not measured.
reliability-doc: $(STAMP)
	$(BIN)/python tools/reliability_doc.py

clean:
	rm -rf $(VENV) build *.egg-info
