"""Prefect flows over the DVC DAG: the pipeline flow, its schedules and the new-data trigger.

dvc.yaml stays the single source of truth: `pipelines.dag` reads the stages (foreach items
expanded) from DVC itself, and `pipelines.flow` runs each one with `dvc repro --single-item`.
"""
