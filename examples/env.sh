# Sourced by the shell examples: the project's virtual environment (scripts/setup.sh makes it),
# whether or not it is activated. PYTHON and MLVQ override the two commands.
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
VENV=${MLVQ_VENV:-$ROOT/.venv}
PY=${PYTHON:-$VENV/bin/python}
MLVQ=${MLVQ:-$VENV/bin/mlvq}
if ! "$PY" -c 'import numpy, mlvq' 2>/dev/null; then
  echo "$PY cannot import numpy and mlvq: run 'bash scripts/setup.sh' first (or set PYTHON)" >&2
  exit 1
fi

# `mlvq serve` on loopback port $1 (further arguments go to serve) in the background, stopped when
# the script exits; returns once the service is ready.
serve_until_ready() {
  local port=$1
  shift
  "$MLVQ" serve "$@" --port "$port" --grpc-port -1 &
  server=$!
  trap 'kill "$server" 2>/dev/null; wait "$server" 2>/dev/null || true' EXIT
  until curl -sf "http://127.0.0.1:$port/v2/health/ready" >/dev/null; do
    kill -0 "$server" || { echo "mlvq serve did not start" >&2; exit 1; }
    sleep 0.2
  done
}
