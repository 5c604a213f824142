# Two commands for a fresh machine (see README):
#   make demo   set up .venv, start the debugger on http://127.0.0.1:8000 and register the built-in
#               demo pair (two real ICL-NUIM scans shipped in the package) in it (Ctrl-C stops it)
#   make test   set up .venv with the test tools and run the test suite (the slow cases apart: make test-slow;
#               make test-all runs both; .ci/run runs make test, then make test-slow)
VENV ?= .venv
export VENV

PORT ?= 8000
# the live rerun viewer's ports (0: free ones), e.g. make demo RERUN_GRPC_PORT=9876 RERUN_WEB_PORT=9090
RERUN_GRPC_PORT ?= 0
RERUN_WEB_PORT ?= 0

.PHONY: setup setup-dev demo demo-cli app test test-slow test-all lint clean bench bench-app

setup:
	@bash scripts/setup.sh

setup-dev:
	@bash scripts/setup.sh --dev

demo: setup
	$(VENV)/bin/gegs-app --host 127.0.0.1 --port $(PORT) --demo \
		--rerun-grpc-port $(RERUN_GRPC_PORT) --rerun-web-port $(RERUN_WEB_PORT)

demo-cli: setup
	$(VENV)/bin/gegs register gegs/data/assets/icl_livingroom1_f0000_f0004.npz --json out/demo_result.json

bench: setup
	$(VENV)/bin/gegs bench shared --samples 5000,1000,250 --report out/bench_shared

bench-app: setup
	$(VENV)/bin/gegs-app --host 127.0.0.1 --port $(PORT) --bench out/bench_shared

app: setup
	$(VENV)/bin/gegs-app --host 127.0.0.1 --port $(PORT)

test: setup-dev
	$(VENV)/bin/python -m pytest -q -m "not slow" $(PYTEST_ARGS)

test-slow: setup-dev
	$(VENV)/bin/python -m pytest -q -m slow $(PYTEST_ARGS)

test-all: setup-dev
	$(VENV)/bin/python -m pytest -q $(PYTEST_ARGS)

lint: setup-dev
	$(VENV)/bin/ruff check gegs app tests benchmarks

clean:
	rm -rf out .pytest_cache
