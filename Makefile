# The commands of the README: `make run` (station on the simulator), `make test` and
# `make test-fast`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STATION := $(VENV)/bin/srt-station

.PHONY: setup run demo test test-fast lint chromium postgresql pdf-libs bench clean

setup: $(VENV)/.installed pdf-libs

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

# Starts the station on the simulated fixture and IMU with an embedded SQLite database.
run: setup
	@mkdir -p var
	$(STATION) serve --sim --db var/station.db

# Offline demo: simulate one navigation-grade unit (noise on), process the recording,
# compare with the truth.
demo: setup
	@mkdir -p var
	$(STATION) simulate --out var/demo.npz --grade navigation --seed 1 --truth-out var/demo-truth.json
	$(STATION) process var/demo.npz --truth var/demo-truth.json

# Debian's Chromium for the browser tests (a test tool's own browser download does not work here).
chromium:
	@if [ -x /usr/bin/chromium ]; then :; \
	elif [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; \
	else echo "browser tests need Debian's chromium: sudo apt-get install chromium" >&2; exit 1; fi

# Debian's PostgreSQL server programs for the fleet tests and benchmark: the suite starts a
# throwaway cluster of its own (initdb + pg_ctl in a temporary folder; as root it runs the
# server as the `postgres` account the package creates). No server is left running for it.
postgresql:
	@if ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || command -v initdb >/dev/null; then :; \
	elif [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql; \
	else echo "fleet tests need Debian's postgresql: sudo apt-get install postgresql" >&2; exit 1; fi

# Pango and a font for the certificate's PDF (WeasyPrint). Without them the station runs
# and says that PDFs cannot be made; the certificate page still prints from a browser.
PDF_LIBS := libpango-1.0-0 libpangoft2-1.0-0 libharfbuzz-subset0 fontconfig fonts-dejavu-core
pdf-libs:
	@if ldconfig -p | grep -q 'libpangoft2-1.0.so.0' && ldconfig -p | grep -q 'libharfbuzz-subset.so.0' \
	    && fc-list 2>/dev/null | grep -qi dejavu; then :; \
	elif [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(PDF_LIBS); \
	else echo "PDF certificates need: sudo apt-get install $(PDF_LIBS)" >&2; fi

lint: setup
	$(VENV)/bin/ruff check .

# Two pytest-xdist workers: the tests that run a simulated station against the wall clock
# share one group (tests/conftest.py), so they run one at a time on one worker while the
# other takes the rest. The slowest tests are listed at the end.
TEST_WORKERS ?= 2
PYTEST := $(PY) -m pytest -q -p no:cacheprovider -n $(TEST_WORKERS) --dist loadgroup

test: setup chromium postgresql lint
	$(PYTEST) --durations=15

# The inner loop: no browser, no PostgreSQL, no full calibration, nothing marked slow.
test-fast: setup
	$(PYTEST) -m "not browser and not pg and not calibration and not slow" --durations=10

bench: setup postgresql
	$(PY) -m tests.bench

clean:
	rm -rf $(VENV) var .pytest_cache .ruff_cache
