"""Thin DVC stage entry points: `python -m stages.<name>`; the work is done by the diwa library."""
