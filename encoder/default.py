"""The embedded default material (`mlvq/data/default.mlvq`), made by this pipeline so that
`mlvq serve` and the examples work with no data. Regenerate it with

    python -m mlvq.encoder.default [--out PATH]

Deterministic: the same code gives the same file (synthetic sources with fixed seeds).
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from mlvq.encoder.compress import Settings, Thresholds, compress_btfs
from mlvq.encoder.metrics import material_errors
from mlvq.encoder.synth import synthesize
from mlvq.materialset import Grid

log = logging.getLogger(__name__)

PATH = Path(__file__).resolve().parent.parent / "mlvq" / "data" / "default.mlvq"
GRID = Grid(n_phi=12, n_theta=7, n_alpha=11, n_beta=11, beta_spacing="angle")
QUALITY = 0.35
# name -> (kind, texels per side, seed): a woven fabric and glazed tiles, 8-bit sources
MATERIALS = {"default": ("weave", 32, 7), "tiles": ("tiles", 32, 3)}


def build(quality: float = QUALITY):
    btfs = {name: synthesize(kind, size, seed, name=name)
            for name, (kind, size, seed) in MATERIALS.items()}
    settings = Settings(grid=GRID, color_model="ycbcr",
                        thresholds=Thresholds.from_quality(quality, "ycbcr"))
    mset = compress_btfs(btfs, settings, {
        "command": "python -m mlvq.encoder.default", "quality": quality,
        "materials_source": {n: {"kind": k, "size": s, "seed": sd}
                             for n, (k, s, sd) in MATERIALS.items()}})
    mset.info["errors"] = {n: material_errors(mset, n, b) for n, b in btfs.items()}
    return mset


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=PATH)
    parser.add_argument("--quality", type=float, default=QUALITY)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    t0 = time.perf_counter()
    mset = build(args.quality)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    mset.write(args.out)
    print(f"wrote {args.out}: {args.out.stat().st_size} bytes in {time.perf_counter() - t0:.0f} s")
    for name, err in mset.info["errors"].items():
        print(f"  {name}: PSNR {err['psnr_db']:.2f} dB, Delta E 2000 mean "
              f"{err['delta_e2000_mean']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
