"""Compare two checkouts' pipeline outputs bit for bit: HDF5 datasets, torch checkpoints' tensors, metrics JSON.

  python scripts/same_outputs.py OLD_REPO NEW_REPO [data/relative/path ...]

With no paths, every file under OLD_REPO/data (but checkpoints/ and plots) is compared. Prints one
line per file: `same` (identical bytes), `same tensors` / `same datasets` / `same values` (the
numbers equal bit for bit, with the differences in keys or metadata listed), or `DIFFERENT` with the
first differing entries; exits 1 if any file differs in a number.
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

METADATA = ("params_hash", "world_model_digest")  # hashes of the config and of upstream files, not outputs


def _ignored(key: str) -> bool:
    """Timings, rates per second and metadata hashes: they differ between any two runs or configs."""
    leaf = key.split(".")[-1]
    return leaf in METADATA or leaf.endswith(("seconds", "_per_s", "_digest")) or leaf in ("time", "elapsed")


def _flat(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts and lists -> {dotted.key: leaf}."""
    if isinstance(obj, dict):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    if isinstance(obj, (list, tuple)) and any(isinstance(v, (dict, list, tuple, torch.Tensor)) for v in obj):
        out = {}
        for i, v in enumerate(obj):
            out.update(_flat(v, f"{prefix}{i}."))
        return out
    return {prefix.rstrip("."): obj}


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        return a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return True
    return a == b


def _compare_entries(old: dict[str, Any], new: dict[str, Any]) -> tuple[list, list]:
    """(numbers that differ, keys only on one side); timings and metadata hashes are not compared."""
    differ = [k for k in old.keys() & new.keys() if not _ignored(k) and not _equal(old[k], new[k])]
    only = sorted(f"-{k}" for k in old.keys() - new.keys()) + sorted(f"+{k}" for k in new.keys() - old.keys())
    return sorted(differ), only


def _h5(path: Path) -> dict[str, Any]:
    """Every dataset's array and every attribute (`group@name`) of an HDF5 file."""
    out: dict[str, Any] = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        for name, obj in [("", f)] + [(n, f[n]) for n in f]:
            for k, v in obj.attrs.items():
                out[f"{name}@{k}"] = v
    return out


def compare(old: Path, new: Path) -> tuple[str, bool]:
    """A one-line verdict on two files and whether their numbers differ."""
    if not new.exists():
        return "MISSING in new", True
    if hashlib.md5(old.read_bytes()).digest() == hashlib.md5(new.read_bytes()).digest():
        return "same", False
    suffix = old.suffix
    if suffix == ".pt":
        a, b = (_flat(torch.load(p, weights_only=True, map_location="cpu")) for p in (old, new))
        kind = "tensors"
    elif suffix == ".hdf5":
        a, b, kind = _h5(old), _h5(new), "datasets"
    elif suffix == ".json":
        a, b = (_flat(json.loads(p.read_text())) for p in (old, new))
        kind = "values"
    else:
        return "bytes differ (not compared)", False
    differ, only = _compare_entries(a, b)
    extra = f" (keys {', '.join(only[:8])}{' ...' if len(only) > 8 else ''})" if only else ""
    if differ:
        return f"DIFFERENT: {', '.join(differ[:6])}{' ...' if len(differ) > 6 else ''}{extra}", True
    return f"same {kind}{extra}", False


def main(argv: list[str]) -> int:
    """Compare the given (or all) data/ files of two checkouts; 1 if any number differs."""
    old_root, new_root, rels = Path(argv[0]), Path(argv[1]), argv[2:]
    if not rels:
        rels = sorted(str(p.relative_to(old_root)) for p in (old_root / "data").rglob("*") if p.is_file()
                      and "checkpoints" not in p.parts and "plots" not in p.parts)
    bad = False
    for rel in rels:
        verdict, differs = compare(old_root / rel, new_root / rel)
        bad |= differs
        print(f"{rel}: {verdict}")
    return int(bad)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
