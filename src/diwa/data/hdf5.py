"""Robomimic-style HDF5 episode store with a versioned schema (see docs/data_format.md)."""
from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import h5py
import numpy as np

from diwa.atomic_files import remove_stale_temporaries, temporary_sibling
from diwa.data.schema import IMAGE_PREFIX, check_dataset, check_finite, is_image
from diwa.errors import DataError

SCHEMA_VERSION = 1
KINDS = ("play", "demos", "latents")  # latents: world-model features (obs/features) of demos or of play
_RESERVED_ATTRS = ("schema_version", "env_name", "skill", "params_hash", "kind")
_EPISODE_KEYS = ("obs", "actions", "states", "dones")


@dataclass
class Episode:
    """One episode: obs[t] and states[t] are observed before actions[t] is applied."""

    obs: dict[str, np.ndarray]  # key -> (T, ...); "rgb_*" keys are (T, H, W, 3) uint8
    actions: np.ndarray  # (T, A)
    states: np.ndarray  # (T, S) full simulator state before each action
    success: np.ndarray | None = None  # (T,) bool, per-frame oracle success
    strategy: str | None = None  # the strategy the expert drew (demos); stored as the group's attr 'strategy'

    @property
    def length(self) -> int:
        """Number of frames T."""
        return int(self.actions.shape[0])


def file_digest(path: str | os.PathLike[str]) -> str:
    """Return the sha256 hex digest of the file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _check_episode(ep: Episode, kind: str, obs_keys: list[str] | None, shapes: dict[str, tuple[int, ...]] | None,
                   where: str) -> dict[str, tuple[int, ...]]:
    """Raise DataError if the episode's arrays are inconsistent or differ from earlier episodes' per-frame
    `shapes`; return its own per-frame shapes."""
    actions = np.asarray(ep.actions)
    if actions.ndim != 2:
        raise DataError(f"{where}: actions must be 2-D (T, A), got shape {actions.shape}")
    T = actions.shape[0]
    if T == 0:
        raise DataError(f"{where}: episode has 0 frames")
    if not ep.obs:
        raise DataError(f"{where}: episode has no obs keys")
    if obs_keys is not None and sorted(ep.obs) != obs_keys:
        raise DataError(f"{where}: obs keys {sorted(ep.obs)} differ from earlier episodes' {obs_keys}")
    arrays: dict[str, np.ndarray] = {"actions": actions, **{f"obs/{k}": np.asarray(v) for k, v in ep.obs.items()}}
    arrays["states"] = np.asarray(ep.states)
    if arrays["states"].ndim != 2:
        raise DataError(f"{where}: states must be 2-D (T, S), got shape {arrays['states'].shape}")
    if ep.success is not None:
        arrays["success"] = np.asarray(ep.success)
        if arrays["success"].ndim != 1:
            raise DataError(f"{where}: success must be 1-D (T,), got shape {arrays['success'].shape}")
    elif kind == "demos":
        raise DataError(f"{where}: kind {kind!r} requires per-frame success")
    for name, arr in arrays.items():
        if arr.ndim == 0 or arr.shape[0] != T:
            raise DataError(f"{where}: {name} has shape {arr.shape} but actions has {T} frames")
        if is_image(name):
            if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[-1] != 3:
                raise DataError(f"{where}: image {name} must be uint8 (T, H, W, 3), got {arr.dtype} {arr.shape}")
        elif arr.dtype.kind not in "biuf":
            raise DataError(f"{where}: {name} must be numeric, got dtype {arr.dtype}")
        if shapes is not None and name in shapes and arr.shape[1:] != shapes[name]:
            raise DataError(f"{where}: {name} has per-frame shape {arr.shape[1:]} but earlier episodes have "
                            f"{shapes[name]}")
        if name == "actions" or (name.startswith("obs/") and not is_image(name)):
            with np.errstate(over="ignore"):  # a value float32 cannot hold is stored as inf: rejected below
                stored = arr.astype(np.float32, copy=False)
            check_finite(where, name, stored)
    return {name: arr.shape[1:] for name, arr in arrays.items()}


class EpisodeWriter:
    """Context manager writing episodes to a temp file, atomically renamed onto `path` on success."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        kind: str,
        env_name: str,
        skill: str = "",
        params_hash: str = "",
        attrs: dict[str, Any] | None = None,
    ) -> None:
        if kind not in KINDS:
            raise DataError(f"{path}: kind must be one of {KINDS}, got {kind!r}")
        clash = sorted(set(attrs or {}) & set(_RESERVED_ATTRS))
        if clash:
            raise DataError(f"{path}: extra attrs may not override reserved attrs {clash}")
        self.path = Path(path)
        self.tmp_path = temporary_sibling(self.path)
        self.kind = kind
        self._attrs: dict[str, Any] = {
            "schema_version": SCHEMA_VERSION, "env_name": env_name, "skill": skill,
            "params_hash": params_hash, "kind": kind, **(attrs or {}),
        }
        self._file: h5py.File | None = None
        self._data: h5py.Group | None = None
        self._obs_keys: list[str] | None = None
        self._shapes: dict[str, tuple[int, ...]] | None = None
        self.num_episodes = 0
        self.total_frames = 0

    def __enter__(self) -> EpisodeWriter:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(self.path)
        self._file = h5py.File(self.tmp_path, "w", track_order=True)
        for key, value in self._attrs.items():
            self._file.attrs[key] = value
        self._data = self._file.create_group("data", track_order=True)
        return self

    def add(self, episode: Episode) -> None:
        """Validate and append one episode as /data/demo_<i>."""
        if self._data is None:
            raise DataError(f"{self.path}: EpisodeWriter.add() called outside its 'with' block")
        name = f"demo_{self.num_episodes}"
        self._shapes = _check_episode(episode, self.kind, self._obs_keys, self._shapes, f"{self.path}: /data/{name}")
        self._obs_keys = sorted(episode.obs)
        T = episode.length
        g = self._data.create_group(name, track_order=True)
        g.attrs["num_samples"] = T
        obs = g.create_group("obs", track_order=True)
        for key in self._obs_keys:
            arr = np.asarray(episode.obs[key])
            if key.startswith(IMAGE_PREFIX):  # (T, H, W, 3) uint8, one chunk per frame
                obs.create_dataset(key, data=arr, chunks=(1, *arr.shape[1:]), compression="gzip",
                                   compression_opts=4, shuffle=True, track_times=False)
            else:  # (T, ...)
                obs.create_dataset(key, data=arr.astype(np.float32), track_times=False)
        g.create_dataset("actions", data=np.asarray(episode.actions, np.float32), track_times=False)  # (T, A)
        g.create_dataset("states", data=np.asarray(episode.states, np.float64), track_times=False)  # (T, S)
        dones = np.zeros(T, dtype=bool)  # (T,)
        dones[-1] = True
        g.create_dataset("dones", data=dones, track_times=False)
        if episode.success is not None:
            g.create_dataset("success", data=np.asarray(episode.success, bool), track_times=False)  # (T,)
        if episode.strategy is not None:
            g.attrs["strategy"] = str(episode.strategy)
        self.num_episodes += 1
        self.total_frames += T

    def add_array(self, name: str, array: np.ndarray) -> None:
        """Store a file-level array `/<name>` beside /data (e.g. start_features)."""
        if self._file is None or name == "data" or "/" in name:
            raise DataError(f"{self.path}: cannot add array {name!r} here")
        self._file.create_dataset(name, data=np.asarray(array), track_times=False)

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        assert self._file is not None and self._data is not None
        try:
            if exc_type is None:
                self._data.attrs["total"] = self.total_frames
                self._data.attrs["episodes"] = self.num_episodes
                self._file.flush()
            self._file.close()
            if exc_type is None:
                os.replace(self.tmp_path, self.path)
        finally:
            self._file = self._data = None
            if self.tmp_path.exists():
                self.tmp_path.unlink()


def _attr(value: Any) -> Any:
    """Convert an HDF5 attribute value to a plain Python value."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value


class EpisodeReader:
    """Read-only view of an episode file: dtypes and shapes are validated at open (no data is read), each
    episode's values (finite actions and vector obs) when it is read."""

    def __init__(self, path: str | os.PathLike[str], *, kind: str | None = None, skill: str | None = None,
                 required_obs: Sequence[str] = ()) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise DataError(f"{path}: no such file")
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as e:
            raise DataError(f"{path}: cannot open as HDF5 (file is truncated or not HDF5): {e}") from None
        try:
            self._validate(kind, skill, required_obs)
        except BaseException as e:
            self._file.close()
            if isinstance(e, OSError):
                raise DataError(f"{path}: cannot read HDF5 contents (file is truncated or corrupt): {e}") from None
            raise

    def _validate(self, kind: str | None, skill: str | None, required_obs: Sequence[str]) -> None:
        p, f = self.path, self._file
        self.attrs: dict[str, Any] = {k: _attr(v) for k, v in f.attrs.items()}
        version = self.attrs.get("schema_version")
        if version is None:
            raise DataError(f"{p}: missing file attribute 'schema_version' (not a diwa episode file?)")
        if version != SCHEMA_VERSION:
            raise DataError(f"{p}: schema_version {version} is not supported (this reader expects {SCHEMA_VERSION})")
        file_kind = self.attrs.get("kind")
        if kind is not None and file_kind != kind:
            raise DataError(f"{p}: kind is {file_kind!r} but {kind!r} was expected")
        if skill is not None and self.attrs.get("skill") != skill:
            raise DataError(f"{p}: skill is {self.attrs.get('skill')!r} but {skill!r} was expected")
        if not isinstance(f.get("data"), h5py.Group):
            raise DataError(f"{p}: missing group /data")
        data = f["data"]
        n = len(data)
        if sorted(data) != sorted(f"demo_{i}" for i in range(n)):
            raise DataError(f"{p}: /data must hold demo_0..demo_{n - 1}, found {sorted(data)}")
        required = [*_EPISODE_KEYS, "success"] if file_kind == "demos" else list(_EPISODE_KEYS)
        raw_keys = self.attrs.get("obs_keys")  # collect_play / collect_demos declare the keys they record
        declared_keys = None if raw_keys is None else sorted({str(_attr(k)) for k in np.atleast_1d(raw_keys)})
        declared = {"obs/features": (self.attrs["feat_dim"],)} if "feat_dim" in self.attrs else {}
        first: dict[str, tuple[int, ...]] = {}  # demo_0's per-frame shapes: the file's dims
        self.obs_keys: list[str] = []
        self._lengths: list[int] = []
        for i in range(n):
            where = f"/data/demo_{i}"
            g = data[f"demo_{i}"]
            for key in required:
                if key not in g:
                    raise DataError(f"{p}: {where} is missing {key!r}")
            obs = g["obs"]
            if not isinstance(obs, h5py.Group) or len(obs) == 0:
                raise DataError(f"{p}: {where}/obs must be a non-empty group")
            keys = sorted(obs)
            if i == 0:
                if declared_keys is not None and keys != declared_keys:
                    raise DataError(f"{p}: {where}/obs has keys {keys} but the file declares obs_keys {declared_keys}")
                self.obs_keys = keys
            elif keys != self.obs_keys:
                raise DataError(f"{p}: {where}/obs has keys {keys} but demo_0 has {self.obs_keys}")
            for key in required_obs:
                if key not in obs:
                    raise DataError(f"{p}: {where}/obs is missing required key {key!r}")
            actions = g["actions"]
            if not isinstance(actions, h5py.Dataset) or actions.ndim != 2:
                shape = actions.shape if isinstance(actions, h5py.Dataset) else "a group"
                raise DataError(f"{p}: {where}/actions must be 2-D (T, A), got {shape}")
            T = actions.shape[0]
            optional = ["success"] if "success" in g and "success" not in required else []
            names = [f"obs/{k}" for k in keys] + [k for k in [*required, *optional] if k not in ("obs", "actions")]
            for name in names:
                ds = g[name]
                if not isinstance(ds, h5py.Dataset) or ds.ndim == 0 or ds.shape[0] != T:
                    frames = ds.shape[0] if isinstance(ds, h5py.Dataset) and ds.ndim else "no"
                    raise DataError(f"{p}: {where}/{name} has {frames} frames but actions has {T}")
            for name in ["actions", *names]:
                ds = g[name]
                reference, source = ((declared[name], "the file's feat_dim") if name in declared
                                     else (first.get(name), "/data/demo_0"))
                check_dataset(f"{p}: {where}", name, ds.dtype, ds.shape, reference, source)
                first.setdefault(name, ds.shape[1:])
            self._lengths.append(int(T))
        for attr, expected in (("episodes", n), ("total", sum(self._lengths))):
            if data.attrs.get(attr, expected) != expected:
                raise DataError(f"{p}: /data attr {attr}={data.attrs[attr]} but the file holds {expected}")

    def array(self, name: str) -> np.ndarray:
        """A file-level array written with `EpisodeWriter.add_array`."""
        if not isinstance(self._file.get(name), h5py.Dataset):
            raise DataError(f"{self.path}: missing dataset /{name}")
        array = self._file[name][()]
        check_finite(f"{self.path}: ", name, array)
        return array

    @property
    def num_episodes(self) -> int:
        """Number of episodes in the file."""
        return len(self._lengths)

    @property
    def total_frames(self) -> int:
        """Sum of all episode lengths."""
        return sum(self._lengths)

    def episode(self, i: int) -> Episode:
        """Load episode `i` fully into numpy arrays; DataError if its actions or vector obs are not finite."""
        if not 0 <= i < self.num_episodes:
            raise IndexError(f"{self.path}: episode {i} out of range (0..{self.num_episodes - 1})")
        where = f"{self.path}: /data/demo_{i}"
        g = self._file[f"data/demo_{i}"]
        try:
            episode = Episode(
                obs={k: g["obs"][k][()] for k in self.obs_keys},
                actions=g["actions"][()],  # (T, A)
                states=g["states"][()],  # (T, S)
                success=g["success"][()] if "success" in g else None,  # (T,)
                strategy=self.strategy(i),
            )
        except OSError as e:
            raise DataError(f"{where}: cannot read its data (file is corrupt): {e}") from None
        check_finite(where, "actions", episode.actions)
        for key, value in episode.obs.items():
            check_finite(where, f"obs/{key}", value)
        return episode

    def strategy(self, i: int) -> str | None:
        """The strategy recorded for episode `i` (its expert's draw); None when the file does not record one."""
        if not 0 <= i < self.num_episodes:
            raise IndexError(f"{self.path}: episode {i} out of range (0..{self.num_episodes - 1})")
        value = self._file[f"data/demo_{i}"].attrs.get("strategy")
        return None if value is None else str(_attr(value))

    def strategies(self) -> list[str | None]:
        """Every episode's recorded strategy in order (None where not recorded), without reading any arrays."""
        return [self.strategy(i) for i in range(self.num_episodes)]

    def dones(self, i: int) -> np.ndarray:
        """Load the stored (T,) dones of episode `i`."""
        return self._file[f"data/demo_{i}/dones"][()]

    def __len__(self) -> int:
        return self.num_episodes

    def __iter__(self) -> Iterator[Episode]:
        return (self.episode(i) for i in range(self.num_episodes))

    def close(self) -> None:
        """Close the underlying HDF5 file."""
        self._file.close()

    def __enter__(self) -> EpisodeReader:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
