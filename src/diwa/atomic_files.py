"""Temporary siblings for atomic writes (write `<name>.tmp-<pid>`, then rename), and the sweep of stale ones.

A process killed by SIGKILL between creating its temporary file and renaming it cannot clean up after itself.
The next writer of the same path removes the temporaries whose writing process is gone, so a killed run leaves
no partial file behind once its stage runs again (or the flow starts). A plain `dvc repro` that restores an
output from DVC's run cache runs no stage code, so a stray may stay until then; `.dvcignore` keeps it out of
every DVC output and dependency hash, and `.gitignore` out of git.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

_MARK = ".tmp-"


def temporary_sibling(path: Path) -> Path:
    """The temporary file this process writes before renaming it to `path`: `<name>.tmp-<pid>`."""
    return path.with_name(f"{path.name}{_MARK}{os.getpid()}")


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by another user
        return True
    return True


def _remove_if_stale(candidate: Path, pid_text: str) -> bool:
    """Delete `candidate`, a temporary written by process `pid_text`, if that process is gone; whether it was."""
    if not pid_text.isdigit() or int(pid_text) == os.getpid() or _process_alive(int(pid_text)):
        return False
    candidate.unlink(missing_ok=True)
    return True


def remove_stale_temporaries(path: Path) -> list[Path]:
    """Delete `path`'s temporary siblings left by processes that no longer run; returns what was removed."""
    return [candidate for candidate in path.parent.glob(f"{path.name}{_MARK}*")
            if _remove_if_stale(candidate, candidate.name[len(path.name) + len(_MARK):])]


def sweep_stale_temporaries(folder: Path) -> list[Path]:
    """Delete every `*.tmp-<pid>` under `folder` whose writing process is gone (e.g. left beside an output that
    DVC then restored from its cache without running the stage); returns what was removed."""
    candidates = folder.rglob(f"*{_MARK}*") if folder.is_dir() else ()
    return [c for c in candidates
            if c.name.rpartition(_MARK)[0] and c.is_file() and _remove_if_stale(c, c.name.rpartition(_MARK)[2])]


@contextmanager
def replaced_atomically(path: Path) -> Iterator[Path]:
    """Yield the temporary file to write; on leaving, rename it to `path` (stale temporaries swept first).

    If the block raises, the temporary file is removed and an existing `path` is left untouched.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = temporary_sibling(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
