#!/usr/bin/env bash
# The sphere scene (sphere.xml) in Mitsuba 3 with `mlvq mitsuba`: locally with importance
# sampling from the codebooks and with cosine sampling, then through an `mlvq serve` started
# here on loopback, with importance sampling through its /sample route.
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

serve_until_ready "$PORT"   # the packaged default set, as sphere.xml uses
"$MLVQ" mitsuba "$SCENE" "${SIZE[@]}" --url "http://127.0.0.1:$PORT" \
  -o "$OUT/service.exr" --png "$OUT/service.png"
echo "wrote $OUT/importance.exr $OUT/cosine.exr $OUT/service.exr (and .png)" >&2
