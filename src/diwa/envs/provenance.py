"""What an environment is made of, for DVC: the source files of an imported env's module and the versions of
the packages it runs on, as one JSON-able record (stage env_info writes it; the stages that build the env
depend on that file, so editing an external env module or upgrading its simulator re-runs them).
"""
from __future__ import annotations

import hashlib
import importlib
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from diwa.envs.registry import get_env_spec

SOURCE_SUFFIXES = (".py", ".xml", ".json", ".yaml", ".yml", ".urdf", ".obj", ".stl")  # an env package's own files


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def module_sources(module_name: str) -> dict[str, str]:
    """sha256 of the files a module is made of, by path relative to its top-level package's parent (sorted):
    the file itself for a top-level module, every source file under the top-level package otherwise."""
    module = importlib.import_module(module_name)
    file = getattr(module, "__file__", None)
    if file is None:
        return {}
    top = sys.modules[module_name.split(".", 1)[0]]
    top_file = Path(getattr(top, "__file__", None) or file).resolve()
    if top_file.name != "__init__.py":  # a single-file module
        return {top_file.name: _sha256(top_file)}
    package_dir = top_file.parent
    files = sorted(p for p in package_dir.rglob("*") if p.is_file() and p.suffix in SOURCE_SUFFIXES
                   and "__pycache__" not in p.parts)
    return {str(p.relative_to(package_dir.parent)): _sha256(p) for p in files}


def _versions(names: list[str]) -> dict[str, str | None]:
    """Installed version of each distribution (None: not installed)."""
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def env_fingerprint(name: str) -> dict[str, Any]:
    """The record of env `name` (params env.name): its spec's name, its module's sources, its packages' versions.

    A built-in env (playtable) has no sources here: its code is src/diwa/envs, a dep of its stages already.
    An imported one ('package.module:function') lists its module's files and the distribution that holds them.
    """
    spec = get_env_spec(name)
    record: dict[str, Any] = {"env_name": name, "spec_name": spec.name}
    packages = list(spec.packages)
    if ":" in name:
        module_name = name.split(":", 1)[0]
        record["module"] = module_name
        record["sources"] = module_sources(module_name)
        top = module_name.split(".", 1)[0]
        packages += [d for d in metadata.packages_distributions().get(top, []) if d not in packages]
    record["packages"] = _versions(sorted(set(packages)))
    return record
