#!/usr/bin/env bash
# Talking to `mlvq serve` with curl. Start it first:  mlvq serve --material wool.mlvq
set -euo pipefail
URL=${MLVQ_URL:-http://127.0.0.1:8000}
MATERIAL=${1:-$(curl -s "$URL/materials" | python3 -c 'import json,sys; print(json.load(sys.stdin)["materials"][0]["name"])')}

# JSON, for a few rows: (u, v, theta_i, phi_i, theta_v, phi_v) in radians
curl -s "$URL/evaluate" -H 'Content-Type: application/json' \
  -d "{\"material\": \"$MATERIAL\", \"coords\": [[0.25, 0.5, 0.3, 0.0, 0.6, 3.14], [0.1, 0.9, 1.2, 1.0, 0.2, 0.5]]}"
echo

# Raw float32 rows in, raw float32 RGB rows out (the fast path)
python3 -c 'import numpy as np, sys; from mlvq.testing import random_coords; sys.stdout.buffer.write(random_coords(100000).tobytes())' > /tmp/coords.f32
curl -s "$URL/evaluate?material=$MATERIAL&quality=standard" \
  -H 'Content-Type: application/octet-stream' --data-binary @/tmp/coords.f32 -o /tmp/rgb.f32
python3 -c 'import numpy as np; print(np.fromfile("/tmp/rgb.f32", np.float32).reshape(-1, 3)[:3])'

# A .npy file in, .npy out
python3 -c 'import numpy as np; from mlvq.testing import random_coords; np.save("/tmp/coords.npy", random_coords(10))'
curl -s "$URL/evaluate?material=$MATERIAL" -H 'Content-Type: application/x-npy' \
  --data-binary @/tmp/coords.npy -o /tmp/rgb.npy

# Errors are JSON naming what and where
curl -s "$URL/evaluate?material=$MATERIAL" -H 'Content-Type: application/octet-stream' --data-binary 'twenty-five bytes of junk'
echo

# The Open Inference Protocol (KServe v2), JSON tensors
curl -s "$URL/v2/models/$MATERIAL/infer" -H 'Content-Type: application/json' \
  -d '{"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [1, 6], "data": [0.25, 0.5, 0.3, 0.0, 0.6, 3.14]}]}'
echo
curl -s "$URL/v2/health/ready"; echo
curl -s "$URL/v2/models/$MATERIAL/stats"; echo
curl -s "$URL/metrics" | grep '^mlvq_' | head
