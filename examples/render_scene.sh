#!/usr/bin/env bash
# Render with `mlvq render`: the built-in scene locally, then a JSON scene through a service
# started here on loopback.
#
#   bash examples/render_scene.sh [FILE.mlvq]      # default: the packaged default material
#   bash examples/render_scene.sh proposte/        # a BTFbase folder: a real material, as published
#
# Writes $OUT (default /tmp/mlvq-render): default.exr/.png (local), scene.json, service.exr/.png.
set -euo pipefail
source "$(dirname "$0")/env.sh"
MATERIAL=${1:-}
OUT=${OUT:-/tmp/mlvq-render}
PORT=${PORT:-8123}
RENDER=("$MLVQ" render)
mkdir -p "$OUT"

# 1. The default scene (a sphere on a textured floor, a point light), evaluated in this process,
#    with hit-mask and uv channels in the EXR.
local_args=()
[ -n "$MATERIAL" ] && local_args=(--local "$MATERIAL")
"${RENDER[@]}" "${local_args[@]}" -o "$OUT/default.exr" --png "$OUT/default.png" --aov hit --aov uv

# 2. A scene file. Material names come from the set; the first two are used.
serve_args=()
[ -n "$MATERIAL" ] && serve_args=(--material "$MATERIAL")
serve_until_ready "$PORT" "${serve_args[@]}"
read -r A B < <(curl -s "http://127.0.0.1:$PORT/materials" | "$PY" -c \
  'import json,sys; m=[x["name"] for x in json.load(sys.stdin)["materials"]]; print(m[0], m[1 % len(m)])')

cat > "$OUT/scene.json" <<EOF
{
  "camera": {"position": [2.6, 1.8, 3.4], "look_at": [0, 0.5, 0], "up": [0, 1, 0],
             "fov": 42, "width": 800, "height": 600},
  "lights": [
    {"type": "point", "position": [-2, 3.5, 2.5], "intensity": [28, 26, 22]},
    {"type": "directional", "direction": [0.4, -1, -0.6], "irradiance": [0.12, 0.13, 0.18]}
  ],
  "objects": [
    {"type": "plane", "name": "floor", "material": "$B", "normal": [0, 1, 0],
     "tangent": [1, 0, 0], "size": [10, 10], "uv_scale": 1.25},
    {"type": "sphere", "name": "ball", "material": "$A", "center": [0, 0.55, 0],
     "radius": 0.55, "pole": [0, 1, 0], "uv_scale": [4, 2]},
    {"type": "cylinder", "name": "post", "material": "$A", "base": [-1.1, 0, -0.8],
     "axis": [0, 1, 0], "radius": 0.3, "height": 1.2, "uv_scale": [3, 1.5]}
  ],
  "shadows": true
}
EOF
"${RENDER[@]}" "$OUT/scene.json" --url "http://127.0.0.1:$PORT" --quality full \
  -o "$OUT/service.exr" --png "$OUT/service.png" --aov object
echo "wrote $OUT/default.exr $OUT/default.png $OUT/service.exr $OUT/service.png" >&2
