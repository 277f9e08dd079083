#!/usr/bin/env bash
# Set up everything diwa needs on a fresh Debian/Ubuntu machine: system libraries for headless
# MuJoCo rendering, a virtualenv in .venv with the CPU build of torch, diwa with its dev extras and the
# playtable extra (the pinned MuJoCo of the default env).
# Idempotent: a second run only checks. Usage: scripts/setup.sh  (PYTHON=python3.11 to choose)
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
VENV=.venv
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}   # the CPU build; a plain "torch" pulls a multi-GB CUDA build

need_apt=()
ldconfig -p | grep -q libOSMesa.so || need_apt+=(libosmesa6)
ldconfig -p | grep -q 'libGL.so.1' || need_apt+=(libgl1)
command -v git >/dev/null || need_apt+=(git)
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${need_apt[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating $VENV"
  "$PYTHON" -m venv "$VENV"
fi
stamp="$VENV/.diwa-installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "setup: installing Python packages into $VENV (a few minutes on a fresh machine)"
  # --no-compile, then one parallel compileall: pip byte-compiles every file on one core (79 of 136 s here);
  # compileall -j 0 uses every core and skips the packages' own test folders, which nothing imports
  "$VENV/bin/python" -m pip install -q --no-compile --upgrade pip
  "$VENV/bin/python" -m pip install -q --no-compile "$TORCH_SPEC"
  # playtable: the pinned MuJoCo of the default env
  "$VENV/bin/python" -m pip install -q --no-compile -e ".[dev,playtable]"
  site=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
  # a file that does not compile (a package's Python 2 leftovers) is left as source
  "$VENV/bin/python" -m compileall -q -j 0 -x '/tests?/' "$site" >/dev/null || true
  touch "$stamp"
fi
echo "setup: ready ($("$VENV/bin/python" -c 'import torch, mujoco; print(f"torch {torch.__version__}, mujoco {mujoco.__version__}")'))"
