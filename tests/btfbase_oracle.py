"""TEST ORACLE ONLY: the original BTFbase decode (Havran, Filip, Myszkowski), `GetBtfRad`,
transcribed in float64 NumPy from the semantics of its C++ code (ibtfbase.cpp, TBTFbase.cpp,
PDF6D..PDF1D.cpp, IndexAB.cpp, SharCoors.cpp, CIELab.cpp). It is written separately from
mlvq/btfbase.py and kernels/ on purpose, with its own loose parser, so that the import and the
decode are tested against an independent reading of what a folder means. Never used by the
product.

`get_btf_rad` answers what the original answers: values on 0..255, sRGB-encoded (LDR), for the
texel (row, column) and the angles in radians. Where the original reads outside its own tables
(phi_v exactly 0 wraps to 2 pi and indexes past the last phi slice; with codeBtf, any phi_v
other than 0) the oracle is not defined: callers keep away from those rows.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

PI = np.pi


def _table(path: Path, dtype=np.float64) -> np.ndarray:
    words = path.read_text().split()
    nr, nc = int(words[0]), int(words[1])
    return np.array(words[4:4 + nr * nc], dtype=np.float64).astype(dtype).reshape(nr, nc)


class Btfbase:
    """One folder as the original holds it after LoadBtfbase (all materials in one database)."""

    def __init__(self, folder: Path, material: int = 0):
        folder = Path(folder)
        lines = folder.joinpath("all_materialInfo.txt").read_text().split("\n")
        param = [int(t) for t in lines[10].split()]
        self.cos_beta = bool(param[0])
        self.n_beta, self.n_alpha, self.n_theta, self.n_phi = param[1], param[3], param[5], param[7]
        self.code_btf = bool(param[11])
        names = [ln.split()[0] for ln in lines[14:] if ln.strip()]
        name = names[material]
        info = folder.joinpath(f"{name}_materialInfo.txt").read_text().split()
        self.rows_offset, self.cols_offset = int(info[4]), int(info[5])
        hdr_value = float(info[8])
        self.hdr = not (abs(hdr_value - 1) < 1e-6 or abs(hdr_value) < 1e-6)
        self.hdr_value = hdr_value if self.hdr else 1.0
        scale = folder / "scale.txt"
        self.post_scale = float(scale.read_text().split()[0]) if scale.exists() else 1.0
        t = lambda n, dt=np.float64: _table(folder / n, dt)  # noqa: E731
        self.p6_slices = t(f"{name}_PDF6Dslices.txt", np.int64)
        self.p6_scale = t(f"{name}_PDF6Dscale.txt")
        db = "all" if int(lines[3]) else name  # one shared database, or one per material
        self.p4_slices, self.p4_scale = t(f"{db}_PDF4Dslices.txt", np.int64), t(f"{db}_PDF4Dscale.txt")
        self.p3_slices = t(f"{db}_PDF3Dslices.txt", np.int64)
        self.p3_scale = np.maximum(t(f"{db}_PDF3Dscale.txt"), 1e-6)         # floor at load
        self.p2_indices = t(f"{db}_PDF2Dindices.txt", np.int64)
        self.p2_slices = t(f"{db}_PDF2Dslices.txt", np.int64)
        self.p2_scale = np.maximum(t(f"{db}_PDF2Dscale.txt"), 1e-12)        # floor at load
        self.p2_colours = t(f"{db}_PDF2Dcolours.txt", np.int64)
        self.p1 = t(f"{db}_PDF1Dslice.txt")
        self.iab = t(f"{db}_indexAB.txt", np.int64)
        self.colors = t(f"{db}_colors.txt")
        beta = np.array([np.degrees(np.arcsin(-1 + 2 * i / (self.n_beta - 1)))
                         for i in range(self.n_beta)])
        beta[0], beta[(self.n_beta - 1) // 2], beta[-1] = -90, 0, 90
        self.beta_nodes = beta

    # -- TSharedCoordinates ---------------------------------------------------------------------
    def _beta(self, beta_deg):
        n = self.n_beta
        if self.cos_beta:
            s = np.sin(np.radians(beta_deg))
            i = np.floor((s + 1) / 2 * (n - 1)).astype(np.int64)
            i = np.where(i == n - 1, n - 2, i)
            w = (beta_deg - self.beta_nodes[i]) / (self.beta_nodes[i + 1] - self.beta_nodes[i])
            return i, w
        step = 180 / (n - 1)
        i = np.minimum(np.floor((beta_deg + 90) / step).astype(np.int64), n - 2)
        return i, np.maximum((beta_deg + 90 - i * step) / step, 0)

    def _pdf1(self, row, ib, wb):
        """PDF1D::GetVal with HERMITE_INTERPOLANT and its own tangents."""
        n = self.n_beta
        p0, p1 = self.p1[row, ib], self.p1[row, ib + 1]
        m0 = np.where(ib == 0, p1 - p0, 0.5 * (p1 - self.p1[row, np.maximum(ib - 1, 0)]))
        m1 = np.where(ib == n - 2, p1 - p0, 0.5 * (p1 - p0))
        t2 = wb * wb
        t3 = t2 * wb
        h01 = -2 * t3 + 3 * t2
        h00 = 1 - h01
        h11 = t3 - t2
        h10 = h11 - t2 + wb
        return h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1

    def _iab(self, slice_, ib, wb):
        c0, c1 = self.colors[self.iab[slice_, ib]], self.colors[self.iab[slice_, ib + 1]]
        return (1 - wb)[:, None] * c0 + wb[:, None] * c1

    def _pdf2(self, k2, ia, wa, ib, wb):
        lum, col = self.p2_indices[k2, 0], self.p2_indices[k2, 1]
        l1 = self.p2_scale[lum, ia] * self._pdf1(self.p2_slices[lum, ia], ib, wb)
        l2 = self.p2_scale[lum, ia + 1] * self._pdf1(self.p2_slices[lum, ia + 1], ib, wb)
        y = (1 - wa) * l1 + wa * l2
        ab1 = self._iab(self.p2_colours[col, ia], ib, wb)
        ab2 = self._iab(self.p2_colours[col, ia + 1], ib, wb)
        cb = ab1[:, 0] * (1 - wa) + ab2[:, 0] * wa
        cr = ab1[:, 1] * (1 - wa) + ab2[:, 1] * wa
        return self._user_cm_to_rgb(y, cb, cr)

    def _user_cm_to_rgb(self, y, cb, cr):
        if self.hdr:
            return _logluv_to_rgb(y, cb, cr, 256.0 if self.code_btf else 1.0)
        k = 256.0 if self.code_btf else 1.0
        rgb = np.stack([y * 1.1643828 + cr * 1.5960273 - 222.921 / k,
                        y * 1.1643828 - cb * 0.39176172 - cr * 0.81296875 + 135.576 / k,
                        y * 1.1643828 + cb * 2.0172344 - 276.836 / k], axis=1)
        return np.maximum(rgb, 0)

    def _pdf3(self, k3, it, wt, *light):
        last = it >= self.n_theta - 1
        it1 = np.where(last, it, it + 1)
        wt = np.where(last, 0.0, wt)
        a = self._pdf2(self.p3_slices[k3, it], *light)
        b = self._pdf2(self.p3_slices[k3, it1], *light)
        s1 = self.p3_scale[k3, it] * (1 - wt)
        s2 = np.where(last, 0.0, self.p3_scale[k3, it1] * wt)
        return a * s1[:, None] + b * s2[:, None]

    def get_btf_rad(self, row, col, theta_i, phi_i, theta_v, phi_v) -> np.ndarray:
        row, col = np.asarray(row, np.int64), np.asarray(col, np.int64)
        theta_i, theta_v = np.asarray(theta_i, float), np.asarray(theta_v, float)
        # GetBtfRad: both azimuths negated
        phi_i, phi_v = -np.asarray(phi_i, float), -np.asarray(phi_v, float)
        x = (col - self.cols_offset) % self.p6_slices.shape[1]
        y = (row - self.rows_offset) % self.p6_slices.shape[0]
        if not self.code_btf:
            phi_v = np.mod(2 * PI - phi_v, 2 * PI)
            phi_i = np.mod(-phi_i - phi_v - PI / 2, 2 * PI)
            vx, vy = np.cos(phi_i) * np.sin(theta_i), np.sin(phi_i) * np.sin(theta_i)
            beta = np.arcsin(vx)
            alpha = np.arcsin(np.clip(vy / np.cos(beta), -1, 1))
        else:
            vx = np.cos(phi_i - phi_v) * np.sin(theta_i)
            vy = np.sin(phi_i - phi_v) * np.sin(theta_i)
            beta = np.arcsin(np.clip(vy, -1, 1))
            alpha = np.arcsin(np.clip(-vx / np.cos(beta), -1, 1))
        alpha, beta = np.degrees(alpha), np.degrees(beta)
        ib, wb = self._beta(beta)
        step_a = 180 / (self.n_alpha - 1)
        ia = np.minimum(np.floor((90 + alpha) / step_a).astype(np.int64), self.n_alpha - 2)
        wa = np.maximum((alpha + 90 - ia * step_a) / step_a, 0)
        tv, pv = np.degrees(theta_v), np.degrees(phi_v)
        step_t = 90 / (self.n_theta - 1)
        it = np.floor(tv / step_t).astype(np.int64)
        it = np.where(it == self.n_theta, self.n_theta - 1, it)
        wt = np.maximum((tv - it * step_t) / step_t, 0)
        step_p = 360 / self.n_phi
        ip = np.floor(pv / step_p).astype(np.int64)
        wp = (pv - ip * step_p) / step_p
        ip2 = np.where(ip + 1 == self.n_phi, 0, ip + 1)
        k4 = self.p6_slices[y, x] - 1  # 1-based; 0 marks a texel never compressed
        light = (ia, wa, ib, wb)
        a = self._pdf3(self.p4_slices[k4, ip], it, wt, *light)
        b = self._pdf3(self.p4_slices[k4, ip2], it, wt, *light)
        rgb = a * (self.p4_scale[k4, ip] * (1 - wp))[:, None] \
            + b * (self.p4_scale[k4, ip2] * wp)[:, None]
        rgb *= self.p6_scale[y, x][:, None]
        if self.code_btf:
            rgb *= 256.0 * self.post_scale
        elif self.hdr:
            rgb *= 255.0 / self.hdr_value
        below = (theta_i > PI / 2) | (theta_v > PI / 2)
        return np.where(below[:, None], 0.0, rgb)


def _logluv_to_rgb(l, u, v, xyz_divisor):
    """CIELab.cpp LogLuv2Rgb (Mantiuk's luma, 410 u'v'), sRGB encoding included."""
    y = np.where(l < 98.381, 0.056968 * l,
                 np.where(l < 1204.7, 7.3014e-30 * np.power(np.maximum(l + 884.17, 0), 9.9872),
                          32.994 * np.exp(0.0047811 * l)))
    ok = v > 0
    sv = np.where(ok, v, 1.0)
    x = np.where(ok, 9.0 / 4.0 * u / sv * y, 0.0)
    z = np.where(ok, y * (3.0 * 410.0 / sv - 5.0) - x / 3.0, 0.0)
    x, y, z = x / xyz_divisor, y / xyz_divisor, z / xyz_divisor
    rgb = np.stack([x * 3.2406 + y * -1.5372 + z * -0.4986,
                    x * -0.9689 + y * 1.8758 + z * 0.0415,
                    x * 0.0557 + y * -0.2040 + z * 1.0570], axis=1)
    rgb = np.maximum(rgb, 0)
    return np.where(rgb > 0.0031308, 1.055 * np.power(rgb, 1 / 2.4) - 0.055, 12.92 * rgb)
