# The README's commands. `make book` builds the rendered book on the embedded synthetic data;
# `make test` runs the test suite (unit, integration, nbval on the tiny notebooks, a tiny book).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PROFILE ?= cpu
CONSTRAINTS ?= requirements/constraints-cpu.txt
DATA_ROOT ?=
PIP_C := $(if $(CONSTRAINTS),-c $(CONSTRAINTS),)
STAMP := $(VENV)/.smdnets-installed

.PHONY: book test lint format notebooks bench clean venv browser reproduce

venv: $(STAMP)

$(STAMP): pyproject.toml $(CONSTRAINTS)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(PIP_C) -e ".[book,test,dev]"
	$(PY) -m ipykernel install --sys-prefix --name python3 >/dev/null
	touch $(STAMP)

# Execute every notebook with papermill in $(PROFILE), then build the HTML with -W.
# DATA_ROOT (paper profile): the folder holding unrealstereo4k-paper/, kitti2015-paper/, ...
# SEEDS=0,1,2,3,4,5: train every table row with these seeds (default: the profile's, 3 in cpu).
SEEDS ?=
# WORKERS=N: parallel one-thread trainings (default: the usable cores, os.sched_getaffinity).
WORKERS ?=
BOOK_ARGS := --profile $(PROFILE) $(if $(WORKERS),--workers $(WORKERS),)
# when make started (before the install step): the book build's provenance records the wall time
MAKE_START := $(shell date +%s)
BOOK_ENV := SMDNETS_MAKE_START=$(MAKE_START) SMDNETS_PROFILE=$(PROFILE) SMDNETS_RUNS=$(CURDIR)/runs SMDNETS_DATA=$(if $(DATA_ROOT),$(DATA_ROOT),$(CURDIR)/data) $(if $(SEEDS),SMDNETS_SEEDS=$(SEEDS),)

notebooks: $(STAMP)
	$(BOOK_ENV) $(PY) -m smdnets.paper.book.build $(BOOK_ARGS) --execute-only

book: $(STAMP)
	$(BOOK_ENV) $(PY) -m smdnets.paper.book.build $(BOOK_ARGS)

# Train the missing shards of the frozen reference plan (book/results/$(PROFILE)/plan.json) and
# write them into book/results/$(PROFILE)/shards/ (commit them): SEEDS=0,1 PRESETS=a,b to
# choose, WORKERS=N one-thread workers (default 2). `make book` reads the committed shards.
PRESETS ?=
reproduce: $(STAMP)
	$(BOOK_ENV) $(PY) -m smdnets.paper.reference.reproduce --profile $(PROFILE) \
	  $(if $(SEEDS),--seeds $(SEEDS),) $(if $(PRESETS),--presets $(PRESETS),) \
	  --workers $(if $(WORKERS),$(WORKERS),2)

# nbval runs every notebook in the tiny profile; the stores are pinned to absolute paths because
# notebooks execute in notebooks/. One thread per process: the suite runs on 2 shared cores.
TEST_ENV := SMDNETS_PROFILE=tiny SMDNETS_RUNS=$(CURDIR)/runs SMDNETS_DATA=$(CURDIR)/data OMP_NUM_THREADS=1

test: $(STAMP) browser
	$(TEST_ENV) $(PY) -m pytest -q tests notebooks --nbval-lax

# Debian's chromium renders the built book headless (tests/test_book.py: formulas typeset
# offline). Installed when absent and possible (root + apt); otherwise that one test skips.
browser:
	@command -v chromium >/dev/null 2>&1 || (apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium \
	  >/dev/null) || echo "chromium could not be installed: the offline-rendering test will skip"

lint: $(STAMP)
	$(VENV)/bin/ruff check smdnets tests data_scripts notebooks
	$(VENV)/bin/ruff format --check smdnets tests data_scripts

format: $(STAMP)
	$(VENV)/bin/ruff format smdnets tests data_scripts

# Refresh the committed benchmark figures of the book's performance page (book/bench: CSV, notes,
# provenance JSON). BENCH_ARGS= (empty) runs the full sizes; one thread, the machine is shared.
BENCH_ARGS ?= --quick
bench: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m smdnets bench $(BENCH_ARGS) --threads 1 --out book/bench

clean:
	rm -rf _build book/notebooks
