#!/usr/bin/env bash
# Set up mlvq on a fresh Debian/Ubuntu machine: an OpenCL CPU driver (PoCL), LLVM 19 for
# Mitsuba's vectorized variants (Dr.Jit needs LLVM >= 16; Debian's default 14/15 fail), a virtual
# environment in .venv and the package with its service, client, encoder, mitsuba and test extras.
# Idempotent: when pyproject.toml, the extras and the Python have not changed since the last
# run (a stamp in the environment says so), nothing is reinstalled. MLVQ_VENV overrides the
# environment's folder; MLVQ_REINSTALL=1 forces the install.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${MLVQ_VENV:-.venv}
PYTHON=${PYTHON:-python3}
STAMP="$VENV/.mlvq-installed"

as_root() { if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null; then sudo "$@"; else return 1; fi; }

have_opencl_icd() { ls /etc/OpenCL/vendors/*.icd >/dev/null 2>&1; }
LLVM_LIB=/usr/lib/x86_64-linux-gnu/libLLVM-19.so  # where mlvq.clients.mitsuba looks by default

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
  # on its own: a distribution without libllvm19 still gets PoCL above
  if [ ! -e "$LLVM_LIB" ] && [ -z "${DRJIT_LIBLLVM_PATH:-}" ]; then
    echo "setup: installing libllvm19 with apt-get (for Mitsuba's llvm_ad_rgb)"
    (as_root apt-get update -qq && as_root env DEBIAN_FRONTEND=noninteractive \
      apt-get install -y -qq --no-install-recommends libllvm19 >/dev/null) \
      || echo "setup: apt-get could not install libllvm19"
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
fi
extras=test
have_opencl_icd || extras=test,pocl   # pip-only PoCL where no system driver could be installed
# What the install depends on: the project's metadata, the extras and the interpreter.
want="$(sha256sum pyproject.toml | cut -d' ' -f1) $extras $("$VENV/bin/python" -V 2>&1)"
if [ "${MLVQ_REINSTALL:-0}" != 1 ] && [ -x "$VENV/bin/mlvq" ] && [ "$(cat "$STAMP" 2>/dev/null)" = "$want" ]; then
  echo "setup: $VENV is up to date with pyproject.toml (MLVQ_REINSTALL=1 reinstalls)"
else
  echo "setup: installing mlvq[$extras] into $VENV"
  # setuptools notes on every editable install that folders may shadow packages; that one note
  # is silenced, its real warnings (deprecations) still show
  PYTHONWARNINGS="ignore:Editable installation:UserWarning" \
    "$VENV/bin/python" -m pip install -q -e ".[$extras]"
  echo "$want" > "$STAMP"
fi
"$VENV/bin/mlvq" devices || echo "setup: no OpenCL device answers: tests that need one will be skipped"
# Dr.Jit (Mitsuba's llvm_ad_rgb) reads DRJIT_LIBLLVM_PATH: the environment's activate script
# exports it, and mlvq.clients.mitsuba sets it itself where it is unset and the file exists.
if [ -e "$LLVM_LIB" ] && ! grep -q DRJIT_LIBLLVM_PATH "$VENV/bin/activate"; then
  echo "export DRJIT_LIBLLVM_PATH=\${DRJIT_LIBLLVM_PATH:-$LLVM_LIB}" >> "$VENV/bin/activate"
fi
[ -e "${DRJIT_LIBLLVM_PATH:-$LLVM_LIB}" ] || echo "setup: no LLVM >= 16 found: Mitsuba's llvm_ad_rgb variant will not run (apt-get install libllvm19, or set DRJIT_LIBLLVM_PATH); scalar_rgb works"
