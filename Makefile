# rnav: the two commands of the README, and a few more.
#   make sim    set everything up (once) and fly the default simulated mission
#   make test   set everything up (once) and run the whole test suite
PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup sim test test-px4 lint bench bench-smoke bench-flights bench-faults clean

$(STAMP): pyproject.toml constraints/dev.txt scripts/ensure-libusb.sh
	@scripts/ensure-libusb.sh
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check --upgrade pip
	$(BIN)/python -m pip install -q --disable-pip-version-check -c constraints/dev.txt -e '.[dev]'
	@touch $(STAMP)

setup: $(STAMP)

sim: $(STAMP)
	$(BIN)/rnav sim

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy app/core

# The lock-step tests (deterministic whatever the load) on both cores, then the real-time
# ones (marker realtime: deadlines, rates, UDP) alone, as they would fly.
test: $(STAMP) lint
	$(BIN)/pytest -q -n 2 -m 'not realtime and not hardware and not px4_sitl'
	$(BIN)/pytest -q -m 'realtime and not hardware and not px4_sitl'

# rnav against PX4 SITL with the SIH quadrotor, judged from PX4's own log (sitl/README.md):
#   make test-px4 PX4_BUILD=/path/to/PX4-Autopilot/build/px4_sitl_default
# Without PX4_BUILD every test there is skipped, saying why.
test-px4: $(STAMP)
	PX4_BUILD=$(PX4_BUILD) $(BIN)/pytest -q -m px4_sitl tests/px4

bench: $(STAMP)
	$(BIN)/rnav bench nmpc --json out/bench/nmpc.json
	$(BIN)/rnav bench perception --json out/bench/perception.json
	$(BIN)/rnav bench sim --json out/bench/sim.json

# CI's smoke test of the closed-loop benchmarks (a few minutes): a few flights, a few faults,
# the lock-step speed and determinism (the same flight twice).
bench-smoke: $(STAMP)
	$(BIN)/rnav bench sim --repeats 2 --only empty --json out/bench/sim-quick.json
	$(BIN)/rnav bench flights --quick --workers 2 --out out/bench/flights-quick --json out/bench/flights-quick.json
	$(BIN)/rnav bench faults --quick --out out/bench/faults-quick --json out/bench/faults-quick.json

# The full benchmarks (README "Closed loop"): about 45 and 15 minutes on 2 cores.
bench-flights: $(STAMP)
	$(BIN)/rnav bench flights --json out/bench/flights/flights.json

bench-faults: $(STAMP)
	$(BIN)/rnav bench faults --json out/bench/faults/faults.json

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache .mypy_cache
