#!/usr/bin/env bash
# Create .venv (when missing or stale) with CPU torch first, then the project and its dev tools.
# Sourced by scripts/run.sh and scripts/test.sh; safe to run again (does nothing when up to date).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
TORCH_SPEC="${TREND_TORCH:-torch==2.13.0}"  # GPU users: TREND_TORCH=torch (their CUDA build)

# Offscreen rendering needs EGL (or OSMesa). Install Debian's packages when we can.
if ! ldconfig -p 2>/dev/null | grep -q "libEGL_mesa.so.0" || ! ldconfig -p 2>/dev/null | grep -q "libOSMesa.so"; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[bootstrap] installing rendering libraries (EGL, OSMesa)" >&2
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 >/dev/null
  else
    echo "[bootstrap] warning: install libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 for rendering" >&2
  fi
fi

STAMP=".venv/.trend-installed"
WANT="$(cat pyproject.toml | sha256sum | cut -c1-16) $TORCH_SPEC"
if [ ! -x .venv/bin/python ]; then
  echo "[bootstrap] creating .venv" >&2
  "$PY" -m venv .venv
fi
if [ "$(cat "$STAMP" 2>/dev/null)" != "$WANT" ]; then
  echo "[bootstrap] installing $TORCH_SPEC, then the project" >&2
  .venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
  .venv/bin/python -m pip install -q "$TORCH_SPEC" 2>&1 | grep -v "^WARNING: Location" || true
  .venv/bin/python -m pip install -q -e ".[dev]" 2>&1 | grep -v "^WARNING: Location" || true
  .venv/bin/python -c "import torch, metaworld, zenoh, fastapi" >/dev/null
  echo "$WANT" > "$STAMP"
fi
export MUJOCO_GL="${MUJOCO_GL:-egl}"
