"""Synthetic BTFs, image folders, BDIF and array files: round trips, determinism, clear errors."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from mlvq.encoder.btf import BTF, load_npz, product_sampling, ring_directions, save_npz
from mlvq.encoder.folders import read_folder, write_folder
from mlvq.encoder.readers import load_btf
from mlvq.encoder.synth import KINDS, synthesize
from mlvq.encoder.ubo2014 import read_bdif, write_bdif
from mlvq.errors import InvalidInput

SMALL = product_sampling(ring_directions(((0, 1), (45, 4))), ring_directions(((0, 1), (30, 3))))


def small(kind="weave", hdr=False, seed=3, size=8) -> BTF:
    return synthesize(kind, size, seed, hdr=hdr, light=SMALL[0], view=SMALL[1])


@pytest.mark.parametrize("kind", KINDS)
def test_synth_is_deterministic_and_seeded(kind):
    a, b, c = small(kind), small(kind), small(kind, seed=4)
    assert a.images.shape == (20, 8, 8, 3)
    np.testing.assert_array_equal(a.images, b.images)
    assert not np.array_equal(a.images, c.images)
    assert np.isfinite(a.images).all() and a.images.min() >= 0 and a.images.max() > 0


def test_synth_ldr_is_8bit_and_hdr_is_half():
    ldr, hdr = small(hdr=False), small(hdr=True)
    codes = np.round(np.clip(ldr.images, 0, 1) ** (1 / 2.4) * 255)  # near the sRGB codes
    assert len(np.unique(ldr.images)) <= 256 and codes.max() <= 255
    np.testing.assert_array_equal(hdr.images, hdr.images.astype(np.float16).astype(np.float32))
    assert ldr.source_bytes() * 2 == hdr.source_bytes()


def test_synth_shadows_and_parallax_change_the_image():
    b = synthesize("tiles", 16, 1)  # Bonn 81 x 81
    top = b.images[0]                                   # light and view at the pole
    grazing = b.images[np.argmax(b.light[:, 0] + 0 * b.view[:, 0])]
    assert b.n_directions == 81 * 81
    assert np.abs(top - grazing).mean() > 0.02


@pytest.mark.parametrize("per_view,suffix,hdr", [(False, ".png", False), (True, ".png", False),
                                                 (True, ".exr", True), (False, ".jpg", False)])
def test_folder_round_trip(tmp_path, per_view, suffix, hdr):
    b = small(hdr=hdr)
    write_folder(b, tmp_path / "f", suffix, per_view)
    r = read_folder(tmp_path / "f")
    assert r.hdr == hdr and r.images.shape == b.images.shape
    # same direction set (the reader sorts it), same images for the same pairs
    key = lambda x: [tuple(np.round(np.degrees(np.r_[l, v]), 3)) for l, v in zip(x.light, x.view)]  # noqa: E731
    order = {k: i for i, k in enumerate(key(b))}
    idx = [order[k] for k in key(r)]
    if suffix == ".jpg":  # lossy, chroma subsampled: close on average
        assert np.abs(r.images - b.images[idx]).mean() < 0.05
    else:
        np.testing.assert_array_equal(r.images, b.images[idx])
    assert load_btf(tmp_path / "f", crop=(4, 3)).images.shape == (20, 3, 4, 3)


def test_folder_errors_name_the_problem(tmp_path):
    b = small()
    paths = write_folder(b, tmp_path / "f")
    paths[5].unlink()
    with pytest.raises(InvalidInput, match="missing direction"):
        read_folder(tmp_path / "f")
    write_folder(b, tmp_path / "g")
    from PIL import Image
    Image.new("RGB", (5, 8)).save(tmp_path / "g" / "tl000_pl000_tv000_pv000.png")
    with pytest.raises(InvalidInput, match="differs"):
        read_folder(tmp_path / "g")
    write_folder(b, tmp_path / "h")
    (tmp_path / "h" / "tl000_pl000_tv000_pv000.png").write_bytes(b"not a png")
    with pytest.raises(InvalidInput, match="tl000_pl000_tv000_pv000.png"):
        read_folder(tmp_path / "h")
    (tmp_path / "k").mkdir()
    (tmp_path / "k" / "tl000_pl000_tv000.png").write_bytes(b"")
    with pytest.raises(InvalidInput, match="lacks pv"):
        read_folder(tmp_path / "k")
    with pytest.raises(InvalidInput, match="no such"):
        load_btf(tmp_path / "nothing.btf")


def test_bdif_round_trip(tmp_path):
    b = small(hdr=True)
    write_bdif(b, tmp_path / "x.btf", lines_per_chunk=3)   # 8 rows: a short last chunk
    r = read_bdif(tmp_path / "x.btf")
    np.testing.assert_array_equal(r.images, b.images)
    np.testing.assert_allclose(r.light, b.light, atol=1e-6)
    np.testing.assert_allclose(r.view, b.view, atol=1e-6)
    assert r.hdr and load_btf(tmp_path / "x.btf").images.shape == b.images.shape


def test_bdif_malformed(tmp_path):
    b = small(hdr=True)
    good = tmp_path / "good.btf"
    write_bdif(b, good)
    raw = good.read_bytes()
    cases = {"sig.btf": b"!DFMF08FCR" + raw[10:], "short.btf": raw[:-7], "head.btf": raw[:40]}
    meta_size = struct.unpack("<I", raw[10:14])[0]
    cases["meta.btf"] = raw[:10] + struct.pack("<I", meta_size + 4) + raw[14:]
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    with pytest.raises(InvalidInput, match="not a BDIF"):
        read_bdif(tmp_path / "sig.btf")
    with pytest.raises(InvalidInput, match="truncated"):
        read_bdif(tmp_path / "short.btf")
    with pytest.raises(InvalidInput, match="truncated"):
        read_bdif(tmp_path / "head.btf")
    with pytest.raises(InvalidInput, match="short.btf|meta|truncated"):
        read_bdif(tmp_path / "meta.btf")


def test_npz_round_trip(tmp_path):
    for hdr in (False, True):
        b = small(hdr=hdr)
        save_npz(b, tmp_path / "a.npz")
        r = load_npz(tmp_path / "a.npz")
        assert r.hdr == hdr
        np.testing.assert_array_equal(r.images, b.images)


def test_folder_names_with_short_degrees(tmp_path):
    import re

    b = small()
    ref = read_folder(tmp_path / "g") if write_folder(b, tmp_path / "g") else None
    for path in write_folder(b, tmp_path / "f"):   # tl045_pl000_... -> tl45_pl0_...
        path.rename(path.with_name(re.sub(r"(tl|pl|tv|pv)0*(\d)", r"\1\2", path.name)))
    assert (tmp_path / "f" / "tl45_pl90_tv30_pv120.png").exists()
    r = read_folder(tmp_path / "f")
    np.testing.assert_array_equal(r.images, ref.images)
    np.testing.assert_allclose(r.light, ref.light)
    np.testing.assert_allclose(r.view, ref.view)


def test_folder_names_out_of_range(tmp_path):
    for bad in ("tl095_pl000_tv000_pv000.png", "tl000_pl360_tv000_pv000.png"):
        folder = tmp_path / bad[:5]
        folder.mkdir()
        (folder / bad).write_bytes(b"")
        with pytest.raises(InvalidInput, match="out of range"):
            read_folder(folder)


def test_write_folder_refuses_pairs_that_share_a_name(tmp_path):
    b = small()
    b.light[3], b.view[3] = b.light[2], b.view[2]   # the same pair twice
    with pytest.raises(InvalidInput, match="same in whole degrees"):
        write_folder(b, tmp_path / "f")
    assert not (tmp_path / "f").exists()
