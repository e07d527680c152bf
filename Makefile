# Talk2Nav toolkit: every stage is a file target whose prerequisites are its
# inputs, its region config and its code, so an up-to-date stage does nothing.
# Only verbs are phony. `make` alone prints this help.

REGION   ?= helsinki
PYTHON   ?= python3.11
VENV     := .venv
PY       := $(VENV)/bin/python
D        := data/$(REGION)
CFG      := data/regions/$(REGION).toml
PROVIDER ?=
# Where judgements and descriptions come from: `simulated` (the labelled stand-in
# crowd, used by the offline demo) or `app` (export from the annotation app).
CROWD    ?= simulated
STAGE     = $(PY) -m pipeline

.DEFAULT_GOAL := help
.PHONY: help demo test install system-deps serve bench clean clean-region

help: ## show this help
	@echo "Usage: make <target> [REGION=$(REGION)] [PROVIDER=render|google|mapillary|folder]"
	@echo
	@grep -hE '^[a-zA-Z_%/.$$()-]+:.*## ' $(MAKEFILE_LIST) | sed -E 's/:.*## /\t/' | \
		awk -F'\t' '{printf "  \033[1m%-12s\033[0m %s\n", $$1, $$2}'
	@echo
	@echo "Outputs go to data/<region>/. Region configs: $(wildcard data/regions/*.toml)"

# --------------------------------------------------------------------- setup

# The runtime install (what `make demo` needs) and the test tools on top of it.
$(VENV)/.installed: pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e .
	@touch $@

$(VENV)/.installed-dev: $(VENV)/.installed
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $@

install: $(VENV)/.installed-dev ## create .venv and install the project with its test tools

# Debian packages some tests need: Chromium (Playwright's browser tests) and nginx
# (tests/test_deploy.py's reverse proxy). Installed only when missing and when we
# may (root with apt-get); otherwise those tests skip.
system-deps: ## install Debian's chromium and nginx for the browser and proxy tests (needs root)
	@if { [ ! -x /usr/bin/chromium ] || [ ! -x /usr/sbin/nginx ]; } && command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium nginx >/dev/null; \
	fi

# --------------------------------------------------------------------- stages

osm: $(D)/osm/source.json ## fetch (Overpass) or locate the region's OSM data
$(D)/osm/source.json: $(CFG) pipeline/osm.py pipeline/overpass.py | $(VENV)/.installed
	$(STAGE) osm --region $(REGION)

graph: $(D)/graph/stats.json ## build the densified directed city graph, buildings and POIs (+ map.png, graph.graphml for osmnx)
$(D)/graph/stats.json: $(D)/osm/source.json $(CFG) pipeline/graph.py pipeline/_graphml.py pipeline/osm.py pipeline/config.py | $(VENV)/.installed
	$(STAGE) graph --region $(REGION)

routes: $(D)/routes.jsonl ## sample routes: K-means source/destination, A* path (+ routes.png)
$(D)/routes.jsonl: $(D)/graph/stats.json $(CFG) pipeline/routes.py pipeline/_astar.py | $(VENV)/.installed
	$(STAGE) routes --region $(REGION)

# summary.json is written only by a run that reached every node (an interrupted run
# rewrites the index but not the summary), so it is the stage's completion marker.
panos: $(D)/panos/summary.json ## heading-centred 360 panoramas + left/front/right/rear views per route node (PROVIDER=...)
$(D)/panos/summary.json: $(D)/routes.jsonl $(D)/graph/stats.json $(CFG) $(wildcard pipeline/panoramas/*.py) | $(VENV)/.installed
	$(STAGE) panos --region $(REGION) $(if $(PROVIDER),--provider $(PROVIDER))

pairs: $(D)/pairs/tasks.jsonl ## sample "which is the better landmark" pairs for the crowd
$(D)/pairs/tasks.jsonl: $(D)/panos/summary.json $(CFG) ranking/pairs.py | $(VENV)/.installed
	$(STAGE) pairs --region $(REGION) --panos $(D)/panos --out $@

# Judgements come from the annotation app (CROWD=app: `python -m annotation_ui export`)
# or, for the offline demo, from the labelled simulated crowd (CROWD=simulated).
judgements: $(D)/crowd/judgements.jsonl ## pairwise judgements (simulated crowd, or the app's export with CROWD=app)
$(D)/crowd/judgements.jsonl: $(D)/pairs/tasks.jsonl ranking/simulate.py | $(VENV)/.installed
ifeq ($(CROWD),simulated)
	$(STAGE) simulate-rank --tasks $< --panos $(D)/panos --region $(REGION) --out $@
else
	$(PY) -m annotation_ui export --region $(REGION) --out $(D)/crowd
endif

ranker: $(D)/ranker/model.pt ## train the Siamese Huber-rank landmark scorer (+ curve.png, scores.parquet)
$(D)/ranker/model.pt: $(D)/crowd/judgements.jsonl $(CFG) $(wildcard ranking/*.py) | $(VENV)/.installed
	$(STAGE) ranker --region $(REGION) --judgements $< --panos $(D)/panos --out $(D)/ranker

landmarks: $(D)/landmarks.jsonl ## choose 3 landmarks per route (exact submodular selection) + landmark_plots/
$(D)/landmarks.jsonl: $(D)/graph/stats.json $(D)/routes.jsonl $(D)/panos/summary.json $(D)/ranker/model.pt $(CFG) pipeline/landmarks.py pipeline/_select.py | $(VENV)/.installed
	$(STAGE) landmarks --region $(REGION) --graph $(D)/graph --routes $(D)/routes.jsonl --panos $(D)/panos --out $@

descriptions: $(D)/crowd/descriptions.jsonl ## route descriptions (simulated describer, or the app's export with CROWD=app)
follows: $(D)/crowd/follows.jsonl ## walks following the descriptions + the Human row, follows_summary.json (simulated followers, or CROWD=app)
# The simulated crowd pass runs through the real app (in-process, on a local
# port): it imports the tasks, qualifies, steps every route, submits; then
# simulated followers walk the stored descriptions through the follow task
# (never a route they described); then it exports. One recipe, both files.
$(D)/crowd/descriptions.jsonl $(D)/crowd/follows.jsonl &: $(D)/landmarks.jsonl $(D)/routes.jsonl $(D)/pairs/tasks.jsonl annotation_ui/simulate.py annotation_ui/follow.py annotation_ui/navigation.py | $(VENV)/.installed
ifeq ($(CROWD),simulated)
	$(PY) -m annotation_ui.simulate --region $(REGION) --through-app --out $(D)/crowd/
else
	$(PY) -m annotation_ui export --region $(REGION) --out $(D)/crowd
endif

curate: $(D)/curated/descriptions.jsonl ## clean and spell-check descriptions, flag guideline breaches (+ report.md)
$(D)/curated/descriptions.jsonl: $(D)/crowd/descriptions.jsonl $(D)/graph/stats.json $(CFG) pipeline/curate.py pipeline/_spell.py | $(VENV)/.installed
	$(STAGE) curate --region $(REGION)

VERSION ?= v1
# The demo's simulated descriptions are never reviewed by a person, so it exports
# with ALLOW_UNREVIEWED=1; the datasheet and manifest record that.
export: $(D)/release/$(VERSION)/checksums.sha256 ## write the versioned release (ALLOW_UNREVIEWED=1 to include pending reviews, RELEASE_URL=https://... its web page)
$(D)/release/$(VERSION)/checksums.sha256: $(D)/curated/descriptions.jsonl $(D)/landmarks.jsonl $(D)/routes.jsonl $(D)/panos/summary.json $(D)/graph/stats.json $(CFG) pipeline/export.py pipeline/splits.py pipeline/memory.py pipeline/env.py pipeline/_stats.py pipeline/_release_schema.py pipeline/_croissant.py pipeline/_hfcard.py pipeline/_graphml.py | $(VENV)/.installed
	$(STAGE) export --region $(REGION) --version $(VERSION) $(if $(ALLOW_UNREVIEWED),--allow-unreviewed) $(if $(RELEASE_URL),--url $(RELEASE_URL))

# The random walk (20 walks per episode, every split: a walk learns nothing, so
# all 12 demo routes count) and the shortest-path oracle, beside the paper's
# Random row; oracle.json is written first, so random.json marks completion.
evaluate: $(D)/eval/random.json ## score the random-walk and oracle baselines on the release (+ random.png, oracle.json)
$(D)/eval/random.json: $(D)/release/$(VERSION)/checksums.sha256 pipeline/evaluate.py pipeline/env.py pipeline/_navkernels.py | $(VENV)/.installed
	$(STAGE) evaluate --release $(D)/release/$(VERSION) --split all --baseline oracle --out $(D)/eval/oracle.json
	$(STAGE) evaluate --release $(D)/release/$(VERSION) --split all --baseline random --repeats 20 --out $@

# --------------------------------------------------------------------- verbs

demo: $(VENV)/.installed ## set everything up and run every stage on the bundled region
	@$(MAKE) --no-print-directory graph routes panos pairs judgements ranker landmarks descriptions curate REGION=$(REGION)
	@$(MAKE) --no-print-directory export REGION=$(REGION) ALLOW_UNREVIEWED=1
	@$(MAKE) --no-print-directory evaluate REGION=$(REGION)
	@echo "demo finished: see $(D)/ (graph/map.png, routes.png, panos/, ranker/curve.png, landmark_plots/, eval/random.png, crowd/follows_summary.json)"

test: $(VENV)/.installed-dev system-deps ## set up and run the whole test suite
	$(PY) -m pytest -q

serve: $(VENV)/.installed ## run the annotation app on 127.0.0.1:5000 (PORT, DATABASE_URL, REGION)
	REGION=$(REGION) $(PY) -m annotation_ui serve

bench: $(VENV)/.installed-dev ## run the benchmarks (figures in bench/RESULTS.md)
	$(PY) bench/graph_routes.py
	$(PY) bench/render.py
	$(PY) bench/fetch.py
	$(PY) bench/ranker.py
	$(PY) bench/landmarks.py
	$(PY) bench/memory.py
	$(PY) bench/export.py
	$(PY) bench/evaluate.py

clean-region: ## delete the generated data of REGION (keeps its config)
	rm -rf $(D)

clean: ## delete all generated data, caches and the virtualenv
	rm -rf $(VENV) .pytest_cache .hypothesis tests/artifacts bench/out
	find data -mindepth 1 -maxdepth 1 ! -name regions -exec rm -rf {} +
