"""Prefect flows over the DVC DAG: the pipeline flow, its schedules and the new-data trigger.

dvc.yaml stays the single source of truth: `pipelines.dag` reads the stages (foreach items
expanded) from DVC itself, and `pipelines.flow` runs each one with `dvc repro --single-item`.
"""

import os

# Prefect's server (ephemeral in the flow, `prefect server start` for schedules) sends a telemetry heartbeat that
# tries the network and logs an ERROR on an offline machine: off unless the user sets it
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
