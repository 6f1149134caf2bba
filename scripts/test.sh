#!/usr/bin/env bash
# Set up (scripts/setup.sh), then run the whole test suite on the OpenCL CPU device.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec "${MLVQ_VENV:-.venv}/bin/python" -m pytest -q "$@"
