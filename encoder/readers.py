"""Open any BTF source the encoder reads: an image folder, a UBO2014 BDIF `.btf`, or an array
file (`.npz` written by `mlvq synth --array`)."""

from __future__ import annotations

from pathlib import Path

from mlvq.encoder.btf import BTF, load_npz
from mlvq.encoder.folders import read_folder
from mlvq.encoder.ubo2014 import read_bdif
from mlvq.errors import InvalidInput


def load_btf(path: str | Path, crop: tuple[int, int] | None = None,
             name: str | None = None, progress: bool | str = False) -> BTF:
    path = Path(path)
    if path.is_dir():
        return read_folder(path, crop, name, progress)
    if not path.exists():
        raise InvalidInput(f"{path}: no such file or folder")
    suffix = path.suffix.lower()
    if suffix == ".btf":
        return read_bdif(path, crop, name)
    if suffix == ".npz":
        btf = load_npz(path, progress)
        btf = btf.crop(*crop) if crop else btf
        if name:
            btf.name = name
        return btf
    raise InvalidInput(f"{path}: unknown BTF source (a folder of images, a UBO2014 .btf, "
                       "or an .npz array file)")
