"""Research probes: what imagination gets right and wrong, on validation starts; `python -m bench.probes.<name>`."""
