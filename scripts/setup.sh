#!/usr/bin/env bash
# Set up mlvq on a fresh Debian/Ubuntu machine: an OpenCL CPU driver (PoCL), a virtual
# environment in .venv and the package with its service, client, encoder and test extras.
# Idempotent; safe to run again. MLVQ_VENV overrides the environment's folder.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${MLVQ_VENV:-.venv}
PYTHON=${PYTHON:-python3}

as_root() { if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null; then sudo "$@"; else return 1; fi; }

have_opencl_icd() { ls /etc/OpenCL/vendors/*.icd >/dev/null 2>&1; }

if command -v apt-get >/dev/null; then
  need=()
  have_opencl_icd || need+=(pocl-opencl-icd ocl-icd-libopencl1)
  "$PYTHON" -c 'import venv, ensurepip' 2>/dev/null || need+=(python3-venv)
  if [ ${#need[@]} -gt 0 ]; then
    echo "setup: installing ${need[*]} with apt-get"
    (as_root apt-get update -qq && as_root env DEBIAN_FRONTEND=noninteractive \
      apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null) \
      || echo "setup: apt-get failed; falling back to PoCL from PyPI"
  fi
fi

[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
extras=test
have_opencl_icd || extras=test,pocl   # pip-only PoCL where no system driver could be installed
"$VENV/bin/python" -m pip install -q -e ".[$extras]"
"$VENV/bin/mlvq" devices
