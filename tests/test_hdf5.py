"""Behaviour of the HDF5 episode store: round trip, determinism, atomicity, validation errors."""
from __future__ import annotations

import os
import re
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from diwa.data import SCHEMA_VERSION, Episode, EpisodeReader, EpisodeWriter, file_digest
from diwa.errors import DataError


def make_episode(rng: np.random.Generator, T: int, success: bool = True) -> Episode:
    """A small random episode with one vector key and one image key."""
    succ = np.zeros(T, dtype=bool)
    succ[T // 2 :] = True
    return Episode(
        obs={
            "scene": rng.standard_normal((T, 5)).astype(np.float32),  # (T, 5)
            "rgb_static": rng.integers(0, 256, (T, 8, 8, 3), dtype=np.uint8),  # (T, 8, 8, 3)
        },
        actions=rng.standard_normal((T, 4)).astype(np.float32),  # (T, 4)
        states=rng.standard_normal((T, 7)),  # (T, 7) float64
        success=succ if success else None,
    )


def write(path: Path, episodes: list[Episode], kind: str = "demos", **kw: object) -> Path:
    with EpisodeWriter(path, kind=kind, env_name="kitchen", skill="open_drawer" if kind == "demos" else "",
                       params_hash="abc123", **kw) as w:
        for ep in episodes:
            w.add(ep)
    return path


@pytest.fixture
def episodes() -> list[Episode]:
    rng = np.random.default_rng(0)
    return [make_episode(rng, T) for T in (6, 3, 9)]


def raises_data_error(path: Path, pattern: str):
    """pytest.raises(DataError) whose message names the file and matches `pattern`."""
    return pytest.raises(DataError, match=re.escape(str(path)) + ".*" + pattern)


def test_round_trip(tmp_path: Path, episodes: list[Episode]) -> None:
    path = write(tmp_path / "sub" / "demos.hdf5", episodes, attrs={"seed": 7})
    with EpisodeReader(path, kind="demos", required_obs=["scene", "rgb_static"]) as r:
        assert r.attrs == {"schema_version": SCHEMA_VERSION, "env_name": "kitchen", "skill": "open_drawer",
                           "params_hash": "abc123", "kind": "demos", "seed": 7}
        assert len(r) == r.num_episodes == 3
        assert r.total_frames == 18
        assert r.obs_keys == ["rgb_static", "scene"]
        assert [got.length for got in r] == [6, 3, 9]  # iteration yields every episode, in order
        for i, (got, want) in enumerate(zip(r, episodes, strict=True)):
            assert got.length == want.length
            for k in want.obs:
                np.testing.assert_array_equal(got.obs[k], want.obs[k])
            assert got.obs["rgb_static"].dtype == np.uint8
            assert got.obs["scene"].dtype == np.float32
            np.testing.assert_array_equal(got.actions, want.actions)
            assert got.actions.dtype == np.float32
            np.testing.assert_array_equal(got.states, want.states)
            assert got.states.dtype == np.float64
            np.testing.assert_array_equal(got.success, want.success)
            dones = r.dones(i)
            assert dones.dtype == bool and dones.shape == (want.length,)
            assert dones[-1] and not dones[:-1].any()
    with h5py.File(path, "r") as f:
        assert f["data"].attrs["total"] == 18 and f["data"].attrs["episodes"] == 3
        assert f["data/demo_1"].attrs["num_samples"] == 3


def test_play_without_success(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    path = write(tmp_path / "play.hdf5", [make_episode(rng, 4, success=False)], kind="play")
    with EpisodeReader(path, kind="play") as r:
        assert r.attrs["skill"] == ""
        assert r.episode(0).success is None


def test_identical_data_gives_identical_bytes(tmp_path: Path, episodes: list[Episode]) -> None:
    a = write(tmp_path / "a.hdf5", episodes)
    time.sleep(1.1)  # timestamps, if any were stored, would differ
    b = write(tmp_path / "b.hdf5", episodes)
    assert file_digest(a) == file_digest(b)
    a2 = write(tmp_path / "a.hdf5", episodes)  # overwriting in place too
    assert file_digest(a2) == file_digest(b)


def test_image_dataset_chunked_gzip(tmp_path: Path, episodes: list[Episode]) -> None:
    path = write(tmp_path / "demos.hdf5", episodes)
    with h5py.File(path, "r") as f:
        ds = f["data/demo_0/obs/rgb_static"]
        assert ds.dtype == np.uint8 and ds.shape == (6, 8, 8, 3)
        assert ds.chunks == (1, 8, 8, 3)
        assert ds.compression == "gzip" and ds.compression_opts == 4 and ds.shuffle


def test_exception_leaves_no_file(tmp_path: Path, episodes: list[Episode]) -> None:
    path = tmp_path / "demos.hdf5"
    with pytest.raises(RuntimeError):
        with EpisodeWriter(path, kind="demos", env_name="kitchen") as w:
            w.add(episodes[0])
            assert w.tmp_path.exists() and not path.exists()
            raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []


def test_writer_sweeps_temporaries_of_killed_writers(tmp_path: Path, episodes: list[Episode]) -> None:
    """A writer killed by SIGKILL leaves <name>.tmp-<pid>; the next writer of that path removes it."""
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f"demos.hdf5.tmp-{int(dead.stdout)}"  # that process has exited
    live = tmp_path / f"demos.hdf5.tmp-{os.getppid()}"  # a running process: maybe still writing, kept
    other = tmp_path / f"other.hdf5.tmp-{int(dead.stdout)}"  # another file's temporary, not ours to touch
    for p in (stale, live, other):
        p.write_bytes(b"partial")
    write(tmp_path / "demos.hdf5", episodes)
    assert sorted(os.listdir(tmp_path)) == sorted(["demos.hdf5", live.name, other.name])


def test_exception_preserves_existing_file(tmp_path: Path, episodes: list[Episode]) -> None:
    path = write(tmp_path / "demos.hdf5", episodes)
    before = file_digest(path)
    with pytest.raises(DataError):
        with EpisodeWriter(path, kind="demos", env_name="kitchen") as w:
            w.add(episodes[0])
            w.add(Episode(obs=episodes[1].obs, actions=np.zeros((3, 4)), states=np.zeros((3, 7))))  # no success
    assert file_digest(path) == before
    assert os.listdir(tmp_path) == ["demos.hdf5"]


@pytest.mark.parametrize(
    ("mutate", "pattern"),
    [
        (lambda ep: setattr(ep, "actions", ep.actions[:, 0]), "actions must be 2-D"),
        (lambda ep: setattr(ep, "states", ep.states[:-1]), "states has shape"),
        (lambda ep: ep.obs.__setitem__("scene", ep.obs["scene"][:-1]), "obs/scene has shape"),
        (lambda ep: ep.obs.__setitem__("rgb_static", ep.obs["rgb_static"].astype(np.float32)), "must be uint8"),
        (lambda ep: setattr(ep, "success", None), "requires per-frame success"),
    ],
)
def test_writer_rejects_bad_episode(tmp_path: Path, mutate, pattern: str) -> None:
    ep = make_episode(np.random.default_rng(2), 5)
    mutate(ep)
    path = tmp_path / "demos.hdf5"
    with raises_data_error(path, "/data/demo_0: .*" + pattern):
        write(path, [ep])
    assert os.listdir(tmp_path) == []


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.hdf5"
    with raises_data_error(path, "no such file"):
        EpisodeReader(path)


def test_truncated_file(tmp_path: Path, episodes: list[Episode]) -> None:
    path = write(tmp_path / "demos.hdf5", episodes)
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(size // 2)
    with raises_data_error(path, "truncated"):
        EpisodeReader(path)


def test_not_hdf5(tmp_path: Path) -> None:
    path = tmp_path / "junk.hdf5"
    path.write_text("hello")
    with raises_data_error(path, "not HDF5"):
        EpisodeReader(path)


def edit(path: Path, fn) -> Path:
    with h5py.File(path, "r+") as f:
        fn(f)
    return path


def test_missing_actions(tmp_path: Path, episodes: list[Episode]) -> None:
    path = edit(write(tmp_path / "demos.hdf5", episodes), lambda f: f.__delitem__("data/demo_2/actions"))
    with pytest.raises(DataError) as e:
        EpisodeReader(path)
    assert str(e.value) == f"{path}: /data/demo_2 is missing 'actions'"


def test_mismatched_lengths(tmp_path: Path, episodes: list[Episode]) -> None:
    def shorten(f: h5py.File) -> None:
        del f["data/demo_0/obs/scene"]
        f["data/demo_0/obs/scene"] = np.zeros((5, 5), np.float32)

    path = edit(write(tmp_path / "demos.hdf5", episodes), shorten)
    with pytest.raises(DataError) as e:
        EpisodeReader(path)
    assert str(e.value) == f"{path}: /data/demo_0/obs/scene has 5 frames but actions has 6"


def test_wrong_schema_version(tmp_path: Path, episodes: list[Episode]) -> None:
    path = edit(write(tmp_path / "demos.hdf5", episodes), lambda f: f.attrs.__setitem__("schema_version", 99))
    with raises_data_error(path, "schema_version 99 is not supported"):
        EpisodeReader(path)


def test_missing_schema_version(tmp_path: Path, episodes: list[Episode]) -> None:
    path = edit(write(tmp_path / "demos.hdf5", episodes), lambda f: f.attrs.__delitem__("schema_version"))
    with raises_data_error(path, "missing file attribute 'schema_version'"):
        EpisodeReader(path)


def test_wrong_kind(tmp_path: Path, episodes: list[Episode]) -> None:
    path = write(tmp_path / "demos.hdf5", episodes)
    with raises_data_error(path, "kind is 'demos' but 'play' was expected"):
        EpisodeReader(path, kind="play")


def test_missing_required_obs(tmp_path: Path, episodes: list[Episode]) -> None:
    path = write(tmp_path / "demos.hdf5", episodes)
    with raises_data_error(path, "/data/demo_0/obs is missing required key 'depth'"):
        EpisodeReader(path, required_obs=["scene", "depth"])


def test_demos_without_success(tmp_path: Path, episodes: list[Episode]) -> None:
    path = edit(write(tmp_path / "demos.hdf5", episodes), lambda f: f.__delitem__("data/demo_1/success"))
    with raises_data_error(path, "/data/demo_1 is missing 'success'"):
        EpisodeReader(path, kind="demos")


def test_missing_data_group(tmp_path: Path, episodes: list[Episode]) -> None:
    path = edit(write(tmp_path / "demos.hdf5", episodes), lambda f: f.__delitem__("data"))
    with raises_data_error(path, "missing group /data"):
        EpisodeReader(path)


def replace_dataset(name: str, value: np.ndarray):
    """An `edit` callback that swaps dataset `name` for `value`."""
    def swap(f: h5py.File) -> None:
        del f[name]
        f[name] = value

    return swap


def with_nan(array: np.ndarray, index: tuple[int, ...]) -> np.ndarray:
    bad = array.copy()
    bad[index] = np.nan
    return bad


@pytest.mark.parametrize(("name", "frame"), [("actions", 2), ("obs/scene", 7)])
def test_non_finite_values_fail_when_the_episode_is_read(tmp_path: Path, episodes: list[Episode], name: str,
                                                         frame: int) -> None:
    want = episodes[2].actions if name == "actions" else episodes[2].obs["scene"]
    path = edit(write(tmp_path / "demos.hdf5", episodes),
                replace_dataset(f"data/demo_2/{name}", with_nan(want, (frame, 1))))
    with EpisodeReader(path) as r:  # opening reads no data, so it passes
        np.testing.assert_array_equal(r.episode(0).actions, episodes[0].actions)
        with pytest.raises(DataError) as e:
            r.episode(2)
    assert str(e.value) == f"{path}: /data/demo_2/{name} has non-finite values (NaN or inf) at frame {frame}"


def test_infinite_start_features_fail(tmp_path: Path, episodes: list[Episode]) -> None:
    path = tmp_path / "latents.hdf5"
    with EpisodeWriter(path, kind="latents", env_name="kitchen", skill="open_drawer") as w:
        w.add(episodes[0])
        w.add_array("start_features", np.array([[0.0, np.inf]], np.float32))
    with EpisodeReader(path) as r, raises_data_error(path, "/start_features has non-finite values"):
        r.array("start_features")


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("data/demo_1/actions", np.array([b"a", b"b", b"c"] * 4).reshape(3, 4),
         "/data/demo_1/actions has dtype |S1 but the schema stores float32"),
        ("data/demo_0/obs/rgb_static", np.zeros((6, 8, 8, 3), np.float32),
         "/data/demo_0/obs/rgb_static has dtype float32 but the schema stores uint8"),
        ("data/demo_2/actions", np.zeros((9, 6), np.float32),
         "/data/demo_2/actions has per-frame shape (6,) but /data/demo_0 has (4,)"),
        ("data/demo_1/obs/scene", np.zeros((3, 5, 2), np.float32),
         "/data/demo_1/obs/scene has per-frame shape (5, 2) but /data/demo_0 has (5,)"),
        ("data/demo_1/obs/rgb_static", np.zeros((3, 8, 8), np.uint8),
         "/data/demo_1/obs/rgb_static must be (T, H, W, 3), got shape (3, 8, 8)"),
        ("data/demo_1/states", np.zeros((3, 7), np.float32),
         "/data/demo_1/states has dtype float32 but the schema stores float64"),
    ],
)
def test_dtype_and_shape_are_checked_at_open(tmp_path: Path, episodes: list[Episode], name: str,
                                             value: np.ndarray, message: str) -> None:
    path = edit(write(tmp_path / "demos.hdf5", episodes), replace_dataset(name, value))
    with pytest.raises(DataError) as e:
        EpisodeReader(path)
    assert str(e.value) == f"{path}: {message}"


def test_features_must_match_the_declared_feat_dim(tmp_path: Path) -> None:
    path = tmp_path / "latents.hdf5"
    with EpisodeWriter(path, kind="latents", env_name="kitchen", skill="open_drawer", attrs={"feat_dim": 8}) as w:
        w.add(Episode(obs={"features": np.zeros((4, 6), np.float32)}, actions=np.zeros((4, 2)),
                      states=np.zeros((4, 3))))
    with pytest.raises(DataError) as e:
        EpisodeReader(path)
    assert str(e.value) == (f"{path}: /data/demo_0/obs/features has per-frame shape (6,) "
                            "but the file's feat_dim has (8,)")


def test_obs_keys_must_match_the_declared_ones(tmp_path: Path, episodes: list[Episode]) -> None:
    ok = write(tmp_path / "ok.hdf5", episodes, attrs={"obs_keys": ["scene", "rgb_static"]})
    with EpisodeReader(ok) as r:
        assert r.obs_keys == ["rgb_static", "scene"]
    path = write(tmp_path / "demos.hdf5", episodes, attrs={"obs_keys": ["scene", "proprio"]})
    with raises_data_error(path, re.escape("/data/demo_0/obs has keys ['rgb_static', 'scene'] but the file "
                                           "declares obs_keys ['proprio', 'scene']")):
        EpisodeReader(path)


def test_skill_is_checked_when_given(tmp_path: Path, episodes: list[Episode]) -> None:
    path = write(tmp_path / "open_drawer.hdf5", episodes)
    with EpisodeReader(path, kind="demos", skill="open_drawer") as r:
        assert r.attrs["skill"] == "open_drawer"
    with pytest.raises(DataError) as e:
        EpisodeReader(path, kind="demos", skill="turn_on_led")
    assert str(e.value) == f"{path}: skill is 'open_drawer' but 'turn_on_led' was expected"


@pytest.mark.parametrize(
    ("mutate", "pattern"),
    [
        (lambda ep: ep.actions.__setitem__((1, 0), np.nan), "/actions has non-finite values .* at frame 1"),
        (lambda ep: ep.obs.__setitem__("scene", np.full((5, 5), 1e39)), "/obs/scene has non-finite values"),
        (lambda ep: setattr(ep, "actions", np.zeros((5, 6), np.float32)), r"actions has per-frame shape \(6,\)"),
        (lambda ep: ep.obs.__setitem__("scene", np.array([[b"x"] * 5] * 5)), "obs/scene must be numeric"),
    ],
)
def test_writer_rejects_what_the_reader_would(tmp_path: Path, episodes: list[Episode], mutate, pattern: str) -> None:
    ep = make_episode(np.random.default_rng(3), 5)
    mutate(ep)
    path = tmp_path / "demos.hdf5"
    with raises_data_error(path, "/data/demo_1.*" + pattern):
        write(path, [episodes[0], ep])
    assert os.listdir(tmp_path) == []


def test_inspect_checks_every_episode(tmp_path: Path, episodes: list[Episode], capsys) -> None:
    from diwa.cli import main

    path = write(tmp_path / "demos.hdf5", episodes)
    main(["inspect", str(path)])
    assert "episodes 3, frames 18, actions (4,), states (7,)" in capsys.readouterr().out
    edit(path, replace_dataset("data/demo_2/actions", with_nan(episodes[2].actions, (8, 0))))
    with pytest.raises(SystemExit) as e:
        main(["inspect", str(path)])
    out, err = capsys.readouterr()
    assert e.value.code == 2 and out == ""
    assert err == f"error: {path}: /data/demo_2/actions has non-finite values (NaN or inf) at frame 8\n"


def test_inspect_empty_file(tmp_path: Path, capsys) -> None:
    from diwa.cli import main

    path = write(tmp_path / "play.hdf5", [], kind="play")
    main(["inspect", str(path), "--kind", "play"])
    assert capsys.readouterr().out.splitlines()[1] == "  episodes 0, frames 0 (the file holds no episodes)"


def test_demo_starts_refuses_another_skills_files(tmp_path: Path, episodes: list[Episode]) -> None:
    from diwa.imagination import demo_starts

    demos = write(tmp_path / "demos.hdf5", episodes)  # skill open_drawer
    latents = tmp_path / "latents.hdf5"
    with EpisodeWriter(latents, kind="latents", env_name="kitchen", skill="open_drawer") as w:
        for ep in episodes:
            w.add(ep)
        w.add_array("start_features", np.stack([ep.obs["scene"][0] for ep in episodes]))
    feats, states = demo_starts(latents, demos, ["scene"], skill="open_drawer")
    np.testing.assert_array_equal(feats, states)  # both are each demo's first scene here
    assert feats.shape == (3, 5)
    with raises_data_error(latents, "skill is 'open_drawer' but 'turn_on_led' was expected"):
        demo_starts(latents, demos, ["scene"], skill="turn_on_led")
