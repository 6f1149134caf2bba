"""`mlvq convert`: a BTFbase folder (docs/specification.md section 5) as a `.mlvq` file."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from mlvq import btfbase
from mlvq.errors import MLVQFormatError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("convert", help="convert a BTFbase folder to a .mlvq file",
                       description="Read a BTFbase folder (all_materialInfo.txt and its tables), "
                                   "every material of it, and write them as one .mlvq file whose "
                                   "decode is the original's GetBtfRad.")
    p.add_argument("folder", metavar="FOLDER", help="the BTFbase folder")
    p.add_argument("-o", "--out", required=True, metavar="OUT.mlvq", help="the file to write")
    p.set_defaults(func=cmd_convert)


def cmd_convert(args: argparse.Namespace) -> int:
    folder = Path(args.folder)
    if not btfbase.is_btfbase_folder(folder):
        raise MLVQFormatError(folder.name, f"is not a BTFbase folder (no {btfbase.INFO})")
    start = time.perf_counter()
    mset = btfbase.read_folder(folder, progress=lambda stage: print(
        f"convert: {time.perf_counter() - start:6.2f} s  reading {stage}", file=sys.stderr))
    out = Path(args.out)
    tmp = out.with_name(out.name + ".part")  # a failed write leaves no half-written OUT
    print(f"convert: {time.perf_counter() - start:6.2f} s  writing {out.name}", file=sys.stderr)
    try:
        mset.write(tmp)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    names = ", ".join(f"{m.name} ({m.width} x {m.height})" for m in mset.materials.values())
    print(f"{out}: {names}; {out.stat().st_size:,d} bytes "
          f"(BTFbase's quantized size {_size(mset)}); {time.perf_counter() - start:.2f} s",
          file=sys.stderr)
    return 0


def _size(mset) -> str:
    size = btfbase.quantized_bytes(mset)
    return f"{size:,d} bytes" if size is not None else "not reported"
