# dsmc pipeline: every target sets up what it needs first (a fresh machine needs only Python 3.11 and make).
.DEFAULT_GOAL := help
SHELL := /bin/bash

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)
OUT    ?= out
SAMPLES := data/samples
DSMC   := $(BIN)/dsmc

.PHONY: help setup demo test tools bench bench-fig3 bench-ablation fuzz lint ingest subsample inspect report learn clean

help:  ## Show this help
	@awk 'BEGIN {FS = ":.*## "} /^[a-zA-Z0-9_-]+:.*## / {printf "  \033[1m%-11s\033[0m %s\n", $$1, $$2}' $(MAKEFILE_LIST)

$(STAMP): pyproject.toml
	@test -n "$(PYTHON)" || { echo "error: python3.11 not found" >&2; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,dask]'
	@rm -f $(VENV)/.installed-*
	@touch $@

setup: $(STAMP)  ## Create .venv and install the project with its dev and dask extras

demo: $(STAMP)  ## Run the whole pipeline on the bundled sample captures and print where the results are
	$(DSMC) run $(SAMPLES) --out $(OUT)/demo
	@echo "demo report: $(OUT)/demo/report.html (per capture: metrics.json, plots, video.webm, track.mcap for Foxglove)"
	@echo "motion exports (BVH, CSV, OpenSim .mot): $(DSMC) export $(OUT)/demo"

test: $(STAMP)  ## Run the test suite (its files in 2 worker processes)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

TOOLS_DEB := chromium blender

tools:  ## Install the system tools some tests drive (Debian: $(TOOLS_DEB)), where apt-get is available
	@if ! command -v apt-get >/dev/null; then echo "tools: no apt-get here; the tests that need $(TOOLS_DEB) will skip"; \
	elif [ "$$(id -u)" != 0 ] && ! command -v sudo >/dev/null; then echo "tools: not root; the tests that need them will skip"; \
	else SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); export DEBIAN_FRONTEND=noninteractive; \
	  $$SUDO apt-get install -y -q --no-install-recommends $(TOOLS_DEB) >/dev/null 2>&1 || \
	  { $$SUDO apt-get update -q >/dev/null && $$SUDO apt-get install -y -q --no-install-recommends $(TOOLS_DEB) >/dev/null; }; fi

FIG3_SAMPLES := 1000,2000,5000,10000,20000,40000,60000,80000

bench: $(STAMP)  ## Run the benchmarks (about 2 hours on 2 cores) and write JSON results under out/bench
	$(DSMC) bench ingest $(SAMPLES) --json $(OUT)/bench/ingest.json
	$(DSMC) bench map --json $(OUT)/bench/map.json
	$(DSMC) bench dynamics --json $(OUT)/bench/dynamics.json
	$(DSMC) bench step --json $(OUT)/bench/step.json
	$(DSMC) bench step --character paper6dof --json $(OUT)/bench/step_paper6dof.json
	$(DSMC) bench track $(SAMPLES)/cmu_13_26_direct_traffic_wave.bvh --json $(OUT)/bench/track.json
	$(DSMC) bench export $(SAMPLES) --json $(OUT)/bench/export.json
	$(DSMC) bench video --json $(OUT)/bench/video.json
	$(DSMC) bench batch $(SAMPLES) --workers 1,2 --set video.enabled=false --json $(OUT)/bench/batch.json
	$(DSMC) bench reach --controller jacobian --protocol central --targets 1000 --json $(OUT)/bench/reach_jacobian_central.json
	$(DSMC) bench reach --controller jacobian --protocol full --targets 1000 --json $(OUT)/bench/reach_jacobian_full.json
	$(MAKE) --no-print-directory bench-fig3

bench-fig3: $(STAMP)  ## Figure 3: DSMC reach failures against map size, both learners (paper6dof), and its plot
	$(DSMC) bench reach --controller dsmc --learner naive --character paper6dof --protocol central --samples $(FIG3_SAMPLES) --targets 1000 --json $(OUT)/bench/fig3_naive_central.json
	$(DSMC) bench reach --controller dsmc --learner active --character paper6dof --protocol central --samples $(FIG3_SAMPLES) --targets 1000 --json $(OUT)/bench/fig3_active_central.json
	$(DSMC) bench reach --controller dsmc --learner naive --character paper6dof --protocol full --samples 20000,80000 --targets 1000 --json $(OUT)/bench/fig3_naive_full.json
	$(DSMC) bench reach --controller dsmc --learner active --character paper6dof --protocol full --samples 20000,80000 --targets 1000 --json $(OUT)/bench/fig3_active_full.json
	$(DSMC) bench plot $(OUT)/bench/fig3_naive_central.json $(OUT)/bench/fig3_active_central.json --out $(OUT)/bench/fig3.png

bench-ablation: $(STAMP)  ## The DSMC in each loop x body dynamics (model, learned, pid) on the samples and the reach benchmark (about 1.5 h of CPU on one core, 2-3 h wall on 2 shared cores)
	$(DSMC) bench dynamics --json $(OUT)/bench/dynamics.json
	$(DSMC) bench ablation $(SAMPLES) --targets 1000 --json $(OUT)/bench/ablation.json

fuzz: $(STAMP)  ## Fuzz every reader with mutated sample files for FUZZ_SECONDS (default 180); bug inputs kept in out/fuzz
	$(BIN)/python -m pipeline.fuzz --seconds $(or $(FUZZ_SECONDS),180) --json $(OUT)/fuzz/fuzz.json --keep $(OUT)/fuzz

lint: $(STAMP)  ## Lint with ruff
	$(BIN)/ruff check pipeline tests

ingest: $(STAMP)  ## Stage 1: ingest INPUT (default: the samples) into canonical captures under out/ingest
	$(DSMC) ingest $(or $(INPUT),$(SAMPLES)) --out $(OUT)/ingest

subsample: $(STAMP)  ## Stages 1-3: retarget and sub-sample INPUT (default: the samples) into targets under out/subsample
	$(DSMC) subsample $(or $(INPUT),$(SAMPLES)) --out $(OUT)/subsample

inspect: $(STAMP)  ## Describe one capture file: make inspect FILE=path
	$(DSMC) inspect $(or $(FILE),$(SAMPLES)/cmu_13_26_direct_traffic_wave.bvh)

report: $(STAMP)  ## Stage 6: rebuild plots, videos and the HTML report of DIR (default: the demo's)
	$(DSMC) report $(or $(DIR),$(OUT)/demo)

learn: $(STAMP)  ## Stage 4: learn the sensory-motor map of the default character (cached)
	$(DSMC) learn

clean:  ## Remove the virtual environment, outputs and caches
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache build *.egg-info
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
