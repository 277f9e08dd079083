"""Throughput benchmarks (bench.collect, bench.world_model, bench.policy, bench.imagination) and research probes
(bench.probes); run each from the repo root as a module, e.g. `python -m bench.collect` (bench/README.md)."""
