"""Per-dataset rules of the episode schema: dtypes, per-frame shapes, finite values (docs/data_format.md)."""
from __future__ import annotations

import numpy as np

from diwa.errors import DataError

IMAGE_PREFIX = "rgb_"
_DTYPES = {"actions": np.float32, "states": np.float64, "dones": np.bool_, "success": np.bool_}


def is_image(name: str) -> bool:
    """Whether an episode dataset name (`obs/<key>`, or a bare obs key) is an image."""
    return name.removeprefix("obs/").startswith(IMAGE_PREFIX)


def expected_dtype(name: str) -> np.dtype:
    """The dtype the writer stores episode dataset `name` (`actions`, `obs/<key>`, ...) with."""
    if name.startswith("obs/"):
        return np.dtype(np.uint8 if is_image(name) else np.float32)
    return np.dtype(_DTYPES[name])


def check_dataset(where: str, name: str, dtype: np.dtype, shape: tuple[int, ...],
                  reference: tuple[int, ...] | None, reference_from: str) -> None:
    """Raise DataError unless a stored dataset has the schema's dtype and the file's per-frame shape `reference`."""
    want = expected_dtype(name)
    if dtype != want:
        raise DataError(f"{where}/{name} has dtype {dtype} but the schema stores {want}")
    if is_image(name) and (len(shape) != 4 or shape[-1] != 3):
        raise DataError(f"{where}/{name} must be (T, H, W, 3), got shape {shape}")
    if name in ("dones", "success") and len(shape) != 1:
        raise DataError(f"{where}/{name} must be 1-D (T,), got shape {shape}")
    if name == "states" and len(shape) != 2:
        raise DataError(f"{where}/{name} must be 2-D (T, S), got shape {shape}")
    if reference is not None and tuple(shape[1:]) != tuple(reference):
        raise DataError(f"{where}/{name} has per-frame shape {tuple(shape[1:])} but {reference_from} "
                        f"has {tuple(reference)}")


def check_finite(where: str, name: str, array: np.ndarray) -> None:
    """Raise DataError naming the first frame with a NaN or infinite value; images and integers pass."""
    if is_image(name) or array.dtype.kind not in "fc":
        return
    finite = np.isfinite(np.atleast_1d(array))
    if not finite.all():
        frame = int(np.argmin(finite.reshape(len(finite), -1).all(axis=1)))
        raise DataError(f"{where}/{name} has non-finite values (NaN or inf) at frame {frame}")
