#!/usr/bin/env bash
# The sphere scene (sphere.xml) in Mitsuba 3 with `mlvq mitsuba`: locally with importance
# sampling from the codebooks and with cosine sampling, then through an `mlvq serve` started
# here on loopback (the service evaluates; it has no sampling route yet, so cosine sampling).
#
#   bash examples/mitsuba/render.sh            # SPP, WIDTH, HEIGHT, OUT, PORT override
#
# Writes $OUT (default /tmp/mlvq-mitsuba): importance.exr/.png, cosine.exr/.png, service.exr/.png.
set -euo pipefail
source "$(dirname "$0")/../env.sh"
OUT=${OUT:-/tmp/mlvq-mitsuba}
PORT=${PORT:-8124}
SCENE="$ROOT/examples/mitsuba/sphere.xml"
SIZE=(-D "width=${WIDTH:-640}" -D "height=${HEIGHT:-360}" --spp "${SPP:-16}")
mkdir -p "$OUT"

"$MLVQ" mitsuba "$SCENE" "${SIZE[@]}" -o "$OUT/importance.exr" --png "$OUT/importance.png"
"$MLVQ" mitsuba "$SCENE" "${SIZE[@]}" -D sampling=cosine -o "$OUT/cosine.exr" --png "$OUT/cosine.png"

"$MLVQ" serve --port "$PORT" --grpc-port -1 &   # the packaged default set, as sphere.xml uses
server=$!
trap 'kill "$server" 2>/dev/null; wait "$server" 2>/dev/null || true' EXIT
until curl -sf "http://127.0.0.1:$PORT/v2/health/ready" >/dev/null; do
  kill -0 "$server" || { echo "mlvq serve did not start" >&2; exit 1; }
  sleep 0.2
done
"$MLVQ" mitsuba "$SCENE" "${SIZE[@]}" -D sampling=cosine --url "http://127.0.0.1:$PORT" \
  -o "$OUT/service.exr" --png "$OUT/service.png"
echo "wrote $OUT/importance.exr $OUT/cosine.exr $OUT/service.exr (and .png)" >&2
