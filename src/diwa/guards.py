"""Guards around training and checkpoints: a NaN/Inf stops a run, a damaged or non-finite file is refused.

The checks only read values (no random draws, no change to the math), so finite training is unchanged.
"""
from __future__ import annotations

import math
import pickle
import zipfile
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from pydantic import ValidationError
from torch import nn

from diwa.errors import DiwaError

ZIP_MAGIC = b"PK\x03\x04"  # what torch.save writes first


class NonFiniteError(DiwaError):
    """A loss or a weight became NaN or infinite during training."""


class CheckpointError(DiwaError):
    """A checkpoint file is missing, empty, truncated, corrupt, of another kind or holds non-finite weights."""


def _describe(value: torch.Tensor) -> str:
    """'nan', 'inf' or '-inf': the first non-finite kind in `value`."""
    if bool(torch.isnan(value).any()):
        return "nan"
    return "inf" if bool((value == math.inf).any()) else "-inf"


def _suffix(hint: str | None) -> str:
    return f" ({hint})" if hint else ""


def check_finite_loss(name: str, step: int, terms: Mapping[str, torch.Tensor | float], hint: str | None = None) -> None:
    """Raise NonFiniteError naming `name`, the term and the step when a loss term is NaN/Inf (one sync for tensors)."""
    tensors = [v.detach().reshape(-1).float() for v in terms.values() if isinstance(v, torch.Tensor)]
    floats_ok = all(math.isfinite(v) for v in terms.values() if not isinstance(v, torch.Tensor))
    if floats_ok and (not tensors or bool(torch.isfinite(torch.cat(tensors)).all())):
        return
    for key, value in terms.items():
        value = torch.as_tensor(value).detach().reshape(-1)
        if not bool(torch.isfinite(value).all()):
            label = "loss" if key == "loss" else f"loss {key}"
            raise NonFiniteError(f"{name}: {label} is {_describe(value)} at step {step}{_suffix(hint)}")


def find_nonfinite(module: nn.Module) -> str | None:
    """The first parameter holding NaN/±Inf or buffer holding NaN ('net.0.weight holds nan'), else None.

    Buffers may hold ±Inf: ChunkDynamics' state bounds are ±Inf until fitted.
    """
    for name, param in module.named_parameters():
        if param.is_floating_point() and not bool(torch.isfinite(param).all()):
            return f"{name} holds {_describe(param.detach())}"
    for name, buffer in module.named_buffers():
        if buffer.is_floating_point() and bool(torch.isnan(buffer).any()):
            return f"{name} holds nan"
    return None


def find_nonfinite_tensor(obj: Any, prefix: str = "") -> str | None:
    """The first floating tensor holding NaN/±Inf in nested dicts, lists and tuples ('state_dict.w holds nan')."""
    if isinstance(obj, torch.Tensor):
        if obj.is_floating_point() and not bool(torch.isfinite(obj).all()):
            return f"{prefix or 'tensor'} holds {_describe(obj)}"
        return None
    items: Iterable[tuple[Any, Any]] = (obj.items() if isinstance(obj, Mapping)
                                        else enumerate(obj) if isinstance(obj, (list, tuple)) else ())
    for key, value in items:
        found = find_nonfinite_tensor(value, f"{prefix}.{key}" if prefix else str(key))
        if found:
            return found
    return None


def check_finite_params(name: str, module: nn.Module, hint: str | None = None) -> None:
    """Raise NonFiniteError naming `name` and the first weight that is NaN/Inf (before a model is saved)."""
    found = find_nonfinite(module)
    if found:
        raise NonFiniteError(f"{name}: weight {found} after training{_suffix(hint)}")


def rerun_hint(made_by: str | None, missing: bool = False) -> str:
    """'; re-run <made_by>' ('; run <made_by> first' for a missing file), or '' without a stage."""
    if not made_by:
        return ""
    return f"; run {made_by} first" if missing else f"; re-run {made_by}"


def read_checkpoint(path: str | Path, *, made_by: str | None = None,
                    map_location: torch.device | str = "cpu") -> dict[str, Any]:
    """torch.load(weights_only=True) of a checkpoint dict; missing, empty, truncated or corrupt is a CheckpointError.

    `made_by` names the stage that writes the file, for the message.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file{rerun_hint(made_by, missing=True)}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: empty file{rerun_hint(made_by)}")
    with path.open("rb") as f:
        zipped = f.read(len(ZIP_MAGIC)) == ZIP_MAGIC
    if zipped:
        _check_zip(path, made_by)  # torch.load does not check the archive's CRCs: zeroed bytes would load silently
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        if zipped and "weights_only" in str(err).lower().replace(" ", "_"):
            raise CheckpointError(f"{path}: refused, holds Python objects other than tensors and plain data "
                                  f"(loaded with weights_only){rerun_hint(made_by)}") from None
        raise CheckpointError(f"{path}: {'truncated or corrupt checkpoint' if zipped else 'not a torch checkpoint'}"
                              f"{rerun_hint(made_by)}") from None
    except Exception:  # torch.load raises RuntimeError, EOFError, IndexError ... on damage
        what = "truncated or corrupt checkpoint" if zipped else "not a torch checkpoint"
        raise CheckpointError(f"{path}: {what}{rerun_hint(made_by)}") from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: not a checkpoint (holds a {type(ckpt).__name__}){rerun_hint(made_by)}")
    return ckpt


def _check_zip(path: Path, made_by: str | None) -> None:
    """A CheckpointError when a member of the torch.save archive fails its CRC or the archive cannot be read."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError):
        raise CheckpointError(f"{path}: truncated or corrupt checkpoint{rerun_hint(made_by)}") from None
    if bad is not None:
        raise CheckpointError(f"{path}: corrupt checkpoint ({bad} fails its checksum){rerun_hint(made_by)}")


@contextmanager
def rebuilding(path: str | Path, what: str, made_by: str | None = None) -> Iterator[None]:
    """Around rebuilding a model from a loaded checkpoint: a missing key or a mismatch is a one-line CheckpointError."""
    try:
        yield
    except KeyError as err:
        raise CheckpointError(f"{path}: not a {what} checkpoint (no {err}){rerun_hint(made_by)}") from None
    except ValidationError as err:  # a config this code no longer reads (a ValueError, so before it)
        first = err.errors()[0]
        where = "".join(f".{part}" for part in first["loc"])
        raise CheckpointError(f"{path}: not a {what} checkpoint (config{where}: {' '.join(first['msg'].split())})"
                              f"{rerun_hint(made_by)}") from None
    except (TypeError, ValueError, RuntimeError) as err:
        said = " ".join(str(err).split()) or type(err).__name__  # one line, e.g. load_state_dict's key lists
        said = said if len(said) <= 160 else said[:157] + "..."
        raise CheckpointError(f"{path}: not a {what} checkpoint ({said}){rerun_hint(made_by)}") from None


def cpu_state_dict(module: nn.Module) -> dict[str, torch.Tensor]:
    """`module.state_dict()` with every tensor on the CPU, so that a checkpoint saved from a GPU loads on a machine
    without one; a CPU module's is its own state dict, unchanged (the same tensors, order and metadata)."""
    state = module.state_dict()
    for key, value in list(state.items()):
        state[key] = value.cpu()
    return state


def check_finite_checkpoint(path: str | Path, module: nn.Module, made_by: str | None = None) -> None:
    """Refuse a loaded model whose weights are NaN/Inf: a CheckpointError naming the file and the weight."""
    found = find_nonfinite(module)
    if found:
        raise CheckpointError(f"{path}: non-finite weights ({found}){rerun_hint(made_by)}")
