"""The MuJoCo that PlayTable's data was recorded with: imported through `require_mujoco`, which says clearly
when it is missing or another version (the physics is part of the data: another MuJoCo gives another play.hdf5).

MuJoCo is the `playtable` extra of the package (`pip install -e '.[playtable]'`, which scripts/setup.sh does),
not a hard dependency, so that an env on another MuJoCo (a foreign benchmark) can share the venv.
"""
from __future__ import annotations

import os
import warnings
from importlib import metadata
from types import ModuleType

from diwa.errors import ConfigError

MUJOCO_VERSION = "4.0.1"  # the pin of pyproject.toml's playtable extra, the version dvc.lock's data came from
UNPINNED = "DIWA_MUJOCO_UNPINNED"  # set to 1 to run PlayTable on another MuJoCo anyway (a warning, other data)


def require_mujoco() -> ModuleType:
    """The `mujoco` module at the pinned version; a ConfigError naming the fix when it is absent or differs."""
    try:
        version = metadata.version("mujoco")
    except metadata.PackageNotFoundError:
        raise ConfigError(f"env playtable needs mujoco=={MUJOCO_VERSION}, which is not installed: "
                          "pip install -e '.[playtable]' (scripts/setup.sh does)") from None
    if version != MUJOCO_VERSION:
        message = (f"env playtable needs mujoco=={MUJOCO_VERSION} (the version its recorded data came from), "
                   f"found {version}: pip install -e '.[playtable]', or set {UNPINNED}=1 to run on {version} "
                   "anyway (its play data will differ from dvc.lock's)")
        if os.environ.get(UNPINNED) != "1":
            raise ConfigError(message)
        warnings.warn(message, stacklevel=2)
    import mujoco

    return mujoco
