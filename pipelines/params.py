"""`--params-set key=value`: validate against diwa's schema, then edit params.yaml in place (comments kept)."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from diwa.errors import ConfigError


def _parse(override: str) -> tuple[list[str], Any]:
    key, _, raw = override.partition("=")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError:
        value = raw
    return key.strip().split("."), value


def _set(doc: Any, parts: list[str], value: Any) -> None:
    from ruamel.yaml.comments import CommentedMap, CommentedSeq

    node = doc
    for part in parts[:-1]:
        node = node[int(part)] if isinstance(node, list) else node.setdefault(part, CommentedMap())
    last: Any = int(parts[-1]) if isinstance(node, list) else parts[-1]
    old = node[last] if (isinstance(node, list) or last in node) else None
    if isinstance(value, list):
        seq = CommentedSeq(value)
        if not isinstance(old, CommentedSeq) or old.fa.flow_style():
            seq.fa.set_flow_style()  # keep `[a, b]` as it was written
        value = seq
    node[last] = value


def apply_params_set(params_file: Path, overrides: Sequence[str]) -> None:
    """Validate `key.path=value` overrides (the stages' `--set` syntax) and write them into params_file.

    Like `dvc exp run -S` in the workspace, the change stays in params.yaml afterwards, so
    params.yaml, dvc.lock and the outputs agree and `git diff params.yaml` shows what was run.
    Only the overridden values change; comments and layout are kept.
    """
    from ruamel.yaml import YAML

    from diwa.config import load_params

    if not params_file.exists():
        raise ConfigError(f"{params_file}: not found (--params-set edits the repository's params.yaml)")
    load_params(params_file, overrides)  # an unknown key or a bad value fails here, before any edit
    before = params_file.read_text()
    rt = YAML()  # round-trip mode
    rt.preserve_quotes = True
    rt.width = 4096
    doc = rt.load(before)
    for override in overrides:
        _set(doc, *_parse(override))
    tmp = params_file.with_name(f"{params_file.name}.tmp-params-set")
    with tmp.open("w") as fh:
        rt.dump(doc, fh)
    tmp.replace(params_file)
    try:
        load_params(params_file)  # what was written must validate
    except ConfigError:
        params_file.write_text(before)
        raise
