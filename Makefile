# diwa: the two commands of the quickstart are `make` (set up + run the pipeline) and `make test`.
SHELL := /bin/bash
VENV := .venv
# the report's results table (diwa.paths.REPORT_MD), printed at the end of a pipeline run by `make results`
REPORT := data/report/summary.md
export PATH := $(CURDIR)/$(VENV)/bin:$(PATH)
export DVC_NO_ANALYTICS := 1
export PREFECT_SERVER_ANALYTICS_ENABLED := false
export PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS := 120

.PHONY: all setup repro repro-serial language results flow schedule compare test test-fast bench experts mlflow-ui clean

all: setup repro  ## set everything up and run the whole pipeline at the default scale

setup:  ## install system libraries, the venv, torch (CPU) and diwa
	@scripts/setup.sh

repro: setup  ## the whole DVC DAG: every stage by `dvc repro --single-item`, independent ones in parallel (the Prefect flow), one torch thread each; nothing starts when every stage is up to date
	@python -m pipelines.uptodate || DIWA_TORCH_THREADS=1 python -m pipelines.flow --task-runner threads --max-workers $$(nproc)
	@$(MAKE) --no-print-directory results

language: setup  ## the language pipeline (language/dvc.yaml: LAD planner, baselines, chains, its report) through the flow, after whatever default stage it reads is out of date
	@python -m pipelines.uptodate --stages language/dvc.yaml || DIWA_TORCH_THREADS=1 python -m pipelines.flow --task-runner threads --max-workers $$(nproc) --stages language/dvc.yaml
	@echo; cat data/report/language.md

repro-serial: setup  ## plain `dvc repro`: the same DAG one stage at a time, grouped as one pipeline run in MLflow
	DIWA_PIPELINE_RUN_ID=$$(python -c 'import uuid; print(uuid.uuid4().hex)') dvc repro
	@$(MAKE) --no-print-directory results

results:  ## print the report's results table, and where the plots and the MLflow runs are
	@test -f $(REPORT) || { echo "no $(REPORT) yet: run make repro" >&2; exit 1; }
	@echo; cat $(REPORT); echo
	@echo "plots: data/plots/ (the report's: report_success.png, report_imagined_vs_real.png)"
	@echo "MLflow: make mlflow-ui, then open http://127.0.0.1:5000 (or diwa compare for a table of pipeline runs)"

flow: setup  ## the same DAG as a Prefect flow (parallel per-skill stages, retries, one MLflow parent run)
	python -m pipelines.flow

schedule: setup  ## serve the flow on its cron schedule and on new data (starts a local Prefect server)
	python -m pipelines.schedule

compare: setup  ## table of pipeline runs from MLflow
	diwa compare

test: setup  ## the whole test suite (what CI runs)
	python -m pytest -q

test-fast: setup  ## unit tests only (skips the end-to-end pipeline tests)
	python -m pytest -q -m "not slow"

bench: setup  ## benchmarks (print measured rates and ratios)
	python -m bench.collect
	python -m bench.world_model

experts: setup  ## success table of the scripted experts, 100 episodes per skill
	diwa experts --episodes 100

mlflow-ui: setup  ## browse runs: http://127.0.0.1:5000
	mlflow ui --backend-store-uri sqlite:///$(CURDIR)/mlflow.db --host 127.0.0.1 --port 5000

clean:  ## remove pipeline outputs and the MLflow store (keeps the venv)
	rm -rf data mlflow.db mlartifacts
