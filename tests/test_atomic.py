"""replaced_atomically: the target appears only on success, and no temporary file outlives its writer."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from diwa.atomic_files import remove_stale_temporaries, replaced_atomically


def test_success_renames_onto_the_target(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "metrics.json"
    with replaced_atomically(target) as tmp:
        tmp.write_text("new")
        assert not target.exists()
    assert target.read_text() == "new"
    assert os.listdir(target.parent) == ["metrics.json"]


def test_exception_removes_the_temporary_and_keeps_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "metrics.json"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="boom"):
        with replaced_atomically(target) as tmp:
            tmp.write_text("partial")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert os.listdir(tmp_path) == ["metrics.json"]


def test_temporaries_of_dead_writers_are_swept(tmp_path: Path) -> None:
    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True, check=True).stdout)  # that process has exited
    target = tmp_path / "metrics.json"
    stale = tmp_path / f"metrics.json.tmp-{dead}"
    live = tmp_path / f"metrics.json.tmp-{os.getppid()}"  # a running process, maybe still writing: kept
    other = tmp_path / f"other.json.tmp-{dead}"  # another target's temporary: not this writer's to remove
    for p in (stale, live, other):
        p.write_text("partial")
    assert remove_stale_temporaries(target) == [stale]
    stale.write_text("partial")
    with replaced_atomically(target) as tmp:
        tmp.write_text("new")
    assert sorted(os.listdir(tmp_path)) == sorted(["metrics.json", live.name, other.name])


def test_a_folder_sweep_removes_every_dead_writers_temporary_and_keeps_live_ones(tmp_path: Path) -> None:
    from diwa.atomic_files import sweep_stale_temporaries

    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True, check=True).stdout)
    (tmp_path / "policy" / "a").mkdir(parents=True)
    stale = [tmp_path / f"dynamics.pt.tmp-{dead}", tmp_path / "policy" / "a" / f"base.pt.tmp-{dead}"]
    live = tmp_path / f"play.hdf5.tmp-{os.getppid()}"
    for p in (*stale, live, tmp_path / "dynamics.pt"):
        p.write_text("x")
    assert sorted(sweep_stale_temporaries(tmp_path)) == sorted(stale)
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["dynamics.pt", live.name]
    assert sweep_stale_temporaries(tmp_path / "missing") == []


def test_dvc_ignores_a_killed_writers_temporary() -> None:
    """A `.tmp-<pid>` left beside an output that DVC restored from its run cache (no stage code ran to sweep it)
    must not change the hash of a directory dependency such as report's data/metrics/finetune."""
    from dvc.repo import Repo

    from diwa.atomic_files import temporary_sibling

    root = Path(__file__).resolve().parents[1]
    output = root / "data" / "metrics" / "finetune" / "open_drawer" / "seed0.json"
    with Repo(str(root)) as repo:
        assert repo.dvcignore.is_ignored_file(str(temporary_sibling(output)))
        assert not repo.dvcignore.is_ignored_file(str(output))
