"""`--params-set key=value`: validate against diwa's schema, then edit params.yaml in place (comments kept)."""
from __future__ import annotations

import io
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


def _render(value: Any) -> str:
    """A value as one line of YAML flow text: 25, null, [0, 1, 2], abc."""
    return yaml.safe_dump([value], default_flow_style=True, width=4096).strip()[1:-1]


def _value_end(lines: list[str], line: int, col: int) -> tuple[int, int]:
    """Where the value written from (line, col) ends, before any comment: (end line, end col); a flow collection
    may run over several lines."""
    text = lines[line]
    if text[col] not in "[{":
        hash_at = text.find(" #", col)
        return line, len((text if hash_at < 0 else text[:hash_at]).rstrip())
    depth, quote = 0, ""
    for ln in range(line, len(lines)):
        for c in range(col if ln == line else 0, len(lines[ln])):
            ch = lines[ln][c]
            if quote:
                quote = "" if ch == quote else quote
            elif ch in "'\"":
                quote = ch
            elif ch in "[{":
                depth += 1
            elif ch in "]}":
                depth -= 1
                if depth == 0:
                    return ln, c + 1
    raise ValueError("unclosed flow collection")


def _edit_text(text: str, parts: list[str], value: Any) -> str | None:
    """`text` with the value at `parts` replaced in place (every other byte kept), or None where the key is not
    written as `key: value` in the file (then the caller re-dumps the document)."""
    from ruamel.yaml import YAML

    node: Any = YAML().load(text)
    for part in parts[:-1]:
        node = node[int(part)] if isinstance(node, list) else node.get(part) if hasattr(node, "get") else None
        if node is None:
            return None
    if isinstance(node, list) or not hasattr(node, "lc") or parts[-1] not in node:
        return None
    line, key_col = node.lc.key(parts[-1])  # the value's own position points at an alias's anchor instead
    lines = text.split("\n")
    after = lines[line][key_col:]
    colon = after.find(":")
    if colon < 0 or not after[colon + 1:].strip() or after[colon + 1:].lstrip().startswith("#"):
        return None  # a block value on the next lines
    col = key_col + colon + 1 + (len(after[colon + 1:]) - len(after[colon + 1:].lstrip()))
    if lines[line][col] == "&":  # keep `&name ` so the file's aliases follow the new value
        rest = lines[line][col:].split(None, 1)
        if len(rest) < 2 or rest[1].startswith("#"):
            return None  # `key: &name` then a block value on the next lines
        col = lines[line].index(rest[1], col + len(rest[0]))
    try:
        end_line, end_col = _value_end(lines, line, col)
    except ValueError:
        return None
    new = _render(value)
    head, tail = lines[line][:col], lines[end_line][end_col:]
    comment = tail.lstrip()
    if comment.startswith("#") and end_line == line:  # keep the comment in its column where the new value fits
        tail = " " * max(1, end_col + len(tail) - len(comment) - col - len(new)) + comment
    lines[line: end_line + 1] = [head + new + tail]
    return "\n".join(lines)


def _redump(text: str, parts: list[str], value: Any) -> str:
    """`text` with the value at `parts` set through a round-trip load and dump (ruamel keeps the comments)."""
    from ruamel.yaml import YAML

    rt = YAML()  # round-trip mode
    rt.preserve_quotes = True
    rt.width = 4096
    rt.representer.add_representer(type(None), lambda r, _: r.represent_scalar("tag:yaml.org,2002:null", "null"))
    doc = rt.load(text)
    _set(doc, parts, value)
    buffer = io.StringIO()
    rt.dump(doc, buffer)
    return buffer.getvalue()


def apply_params_set(params_file: Path, overrides: Sequence[str]) -> None:
    """Validate `key.path=value` overrides (the stages' `--set` syntax) and write them into params_file.

    Like `dvc exp run -S` in the workspace, the change stays in params.yaml afterwards, so
    params.yaml, dvc.lock and the outputs agree and `git diff params.yaml` shows what was run.
    Only the overridden values change: each is replaced in the text where it is written as `key: value`
    (every other line, comment and anchor kept byte for byte); a key the file does not hold is added by a
    round-trip re-dump of the document.
    """
    from diwa.config import load_params

    if not params_file.exists():
        raise ConfigError(f"{params_file}: not found (--params-set edits the repository's params.yaml)")
    load_params(params_file, overrides)  # an unknown key or a bad value fails here, before any edit
    before = params_file.read_text()
    text = before
    for override in overrides:
        parts, value = _parse(override)
        edited = _edit_text(text, parts, value)
        text = _redump(text, parts, value) if edited is None else edited
    tmp = params_file.with_name(f"{params_file.name}.tmp-params-set")
    tmp.write_text(text)
    tmp.replace(params_file)
    try:
        load_params(params_file)  # what was written must validate
    except ConfigError:
        params_file.write_text(before)
        raise
