"""B-mode synthesis from exact labels: the convolution model of speckle, vectorised.

Method (cite this): the image is the envelope of a tissue-scatterer field convolved
with a point-spread function, the convolution model of Bamber & Dickinson (1980,
Phys. Med. Biol. 25(3)) in its fast separable form (Gao et al. 2009, IEEE TUFFC
56(2), "A fast convolution-based methodology to simulate 2-D/3-D cardiac
ultrasound images"). As in mesh-based real-time simulators (Burger et al. 2013,
IEEE TMI 32(3)), the scatterers live in the tissue's *undeformed* coordinates, so
the speckle is identical for a still probe and moves and deforms with the tissue.

- Scatterers: a complex (baseband, I/Q) value per cell of a `scatterer_cell` lattice
  in preop coordinates, from an integer hash of the cell and the seed (no stored
  volume, no global RNG), times the tissue's echogenicity. The baseband PSF of a
  modulated Gaussian pulse acts on circular complex scatterers like a plain
  Gaussian, and the envelope of the sum is Rayleigh speckle.
- PSF: Gaussian; axial width from the pulse, lateral width a Gaussian beam about
  its focus (`w(z) = w0 sqrt(1 + ((z - z_f) / z_R)^2)`), blended between a few
  lateral kernels row by row (depth-dependent resolution).
- Specular interfaces: coherent reflectors where the label changes along the beam
  (capsule, vessel wall, tumour boundary).
- Attenuation: round trip `2 alpha f` dB/cm per tissue plus a loss at each
  interface, accumulated down each beam, so strongly attenuating or reflecting
  structures shadow what lies behind them and vessels (blood attenuates little)
  enhance it; time-gain compensation undoes the nominal parenchyma attenuation.
- Coupling: a beam whose element is not in contact sends nothing into the tissue
  (air), so its column is dark; the PSF's lateral width softens the edge.
- Display: log compression over `dynamic_range_db` to uint8.

Speed (figures in docs/ultrasound.md): everything that depends only on
the geometry and the model is precomputed; labels index float tables with
`cv2.LUT` (interfaces through one byte per (above, below) pair); the scatterer hash
is 32-bit (numpy vectorises uint32 multiplies, not uint64 ones); I and Q sit side by
side in one image with a zero gap, so each PSF kernel is one `cv2.filter2D` call,
and each lateral kernel runs only over the rows it weighs; the TGC, being linear in
depth, folds into the per-pixel loss, whose running sum down the beams comes from
`cv2.integral`; gains and the display scale are folded into one exp, one log and
one `cv2.convertScaleAbs`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np

from twin.ultrasound.labels import Label


class TumourEchogenicity(Enum):
    """Appearance of tumours relative to the parenchyma."""

    HYPOECHOIC = "hypoechoic"  # darker (most hepatocellular carcinomas, many metastases)
    ISOECHOIC = "isoechoic"  # same brightness: visible only by its rim
    HYPERECHOIC = "hyperechoic"  # brighter and attenuating (e.g. calcified): shadows behind


_TUMOUR_ECHO = {
    TumourEchogenicity.HYPOECHOIC: (0.45, 0.8),
    TumourEchogenicity.ISOECHOIC: (1.0, 0.6),
    TumourEchogenicity.HYPERECHOIC: (2.5, 1.1),
}  # (scatterer amplitude relative to parenchyma, attenuation dB/cm/MHz)


@dataclass(frozen=True, slots=True)
class TissueModel:
    """Acoustic parameters of the B-mode model (defaults: 7.5 MHz LUS on liver).

    Attributes:
        frequency: centre frequency, Hz.
        tumour: tumour appearance.
        tumour_attenuation: dB/cm/MHz; None takes the appearance's default.
        parenchyma_attenuation: dB/cm/MHz (liver about 0.5; Goss et al. 1980).
        blood_attenuation: dB/cm/MHz (blood about 0.18).
        vessel_echo: scatterer amplitude of vessel lumens relative to parenchyma.
        capsule, vessel_wall, tumour_rim: specular reflector amplitudes, in units of
            the parenchyma's mean speckle amplitude.
        capsule_loss_db, wall_loss_db, rim_loss_db: one-way transmission losses, dB.
        axial_sigma: PSF axial standard deviation, m.
        lateral_sigma: PSF lateral standard deviation at the focus, m.
        focus_depth: m; rayleigh_range: m.
        scatterer_cell: lattice spacing of the scatterers in preop coordinates, m.
        tgc: fraction of the nominal parenchyma attenuation that the TGC undoes.
        gain_db: overall gain, dB.
        dynamic_range_db: displayed range, dB; parenchyma sits at `level` of it.
        level: grey level (0-1) of the parenchyma's mean amplitude at gain 0.
        noise_db: electronic noise floor relative to the parenchyma, dB.
    """

    frequency: float = 7.5e6
    tumour: TumourEchogenicity = TumourEchogenicity.HYPOECHOIC
    tumour_attenuation: float | None = None
    parenchyma_attenuation: float = 0.5
    blood_attenuation: float = 0.18
    vessel_echo: float = 0.03
    capsule: float = 6.0
    vessel_wall: float = 3.0
    tumour_rim: float = 1.5
    capsule_loss_db: float = 1.0
    wall_loss_db: float = 0.5
    rim_loss_db: float = 0.5
    axial_sigma: float = 0.15e-3
    lateral_sigma: float = 0.3e-3
    focus_depth: float = 0.02
    rayleigh_range: float = 0.012
    scatterer_cell: float = 0.1e-3
    tgc: float = 1.0
    gain_db: float = 0.0
    dynamic_range_db: float = 50.0
    level: float = 0.6
    noise_db: float = -40.0

    def __post_init__(self) -> None:
        if not isinstance(self.tumour, TumourEchogenicity):
            raise TypeError(f"tumour must be a TumourEchogenicity, got {self.tumour!r}")
        positive = ("frequency", "axial_sigma", "lateral_sigma", "rayleigh_range",
                    "scatterer_cell", "dynamic_range_db")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"TissueModel.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.level < 1:
            raise ValueError("level must be in (0, 1)")

    @property
    def tumour_echo(self) -> float:
        return _TUMOUR_ECHO[self.tumour][0]

    @property
    def tumour_alpha(self) -> float:
        a = self.tumour_attenuation
        return _TUMOUR_ECHO[self.tumour][1] if a is None else a


def _gauss(sigma_px: float) -> np.ndarray:
    r = max(1, int(np.ceil(3.0 * sigma_px)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_px) ** 2)
    return (k / k.sum()).astype(np.float32)


_P1, _P2, _P3 = np.uint32(0x9E3779B1), np.uint32(0x85EBCA77), np.uint32(0xC2B2AE3D)
_F1, _F2 = np.uint32(0x7FEB352D), np.uint32(0x846CA68B)
_LN10_20 = np.log(10.0) / 20.0  # dB of amplitude -> nepers


def key32(key: int) -> int:
    """Fold a 64-bit speckle key into the 32-bit key of `hash_cells`."""
    return (int(key) ^ (int(key) >> 32)) & 0xFFFFFFFF


def hash_cells(cells: np.ndarray, key: int) -> np.ndarray:
    """(...) uint32 hash of (..., 3) int32 lattice cells mixed with a 32-bit `key`.

    Odd multipliers (golden-ratio family) combine the three coordinates; Wellons'
    "lowbias32" finalizer (a murmur3-style xor-shift-multiply) mixes the result. All
    arithmetic is modulo 2^32 in uint32, which numpy vectorises (unlike uint64).
    """
    c = cells.astype(np.int32, copy=False).view(np.uint32)
    h = c[..., 0] * _P1
    h ^= c[..., 1] * _P2
    h ^= c[..., 2] * _P3
    h ^= np.uint32(key & 0xFFFFFFFF)
    h ^= h >> np.uint32(16)
    h *= _F1
    h ^= h >> np.uint32(15)
    h *= _F2
    h ^= h >> np.uint32(16)
    return h


def _lut(table: np.ndarray) -> np.ndarray:
    """A (256,) float32 `cv2.LUT` table from a shorter one (zeros beyond)."""
    out = np.zeros(256, np.float32)
    out[: len(table)] = table
    return out


class BModeSynthesizer:
    """Precomputed kernels and lookup tables for one image geometry and tissue model.

    Everything that depends only on the geometry and the tissue model (PSF kernels
    and the rows each applies to, their blend weights, label lookup tables, the TGC
    folded into the attenuation, the noise floor, the display mapping) is computed
    here once; `render` is a fixed sequence of single-pass OpenCV / numpy kernels.

    Args:
        shape: (h, w) image size.
        scale: (2,) (s_x, s_y) m/px.
        n_vessels: number of vessel labels (`Label.VESSEL + i`).
        tissue: the acoustic model.
        key: 64-bit speckle seed (the same key gives the same speckle).
        n_lateral: number of lateral kernels blended over depth.
    """

    def __init__(self, shape: tuple[int, int], scale: np.ndarray, n_vessels: int,
                 tissue: TissueModel, key: int, n_lateral: int = 3) -> None:
        self.shape, self.tissue, self.key = shape, tissue, int(key) & (2**64 - 1)
        self._key32 = key32(self.key)
        h, w = shape
        sx, sy = float(scale[0]), float(scale[1])
        tm = tissue
        nl = Label.VESSEL + n_vessels
        if nl > 256:
            raise ValueError(f"at most {256 - Label.VESSEL} vessels (uint8 labels)")
        echo = np.zeros(nl, np.float32)
        echo[Label.PARENCHYMA] = 1.0
        echo[Label.TUMOUR] = tm.tumour_echo
        echo[Label.VESSEL:] = tm.vessel_echo
        self._echo = _lut(echo)
        f_mhz = tm.frequency * 1e-6
        alpha = np.zeros(nl)  # background: no tissue, nothing comes back anyway
        alpha[Label.PARENCHYMA] = tm.parenchyma_attenuation
        alpha[Label.TUMOUR] = tm.tumour_alpha
        alpha[Label.VESSEL:] = tm.blood_attenuation
        # Round-trip dB lost crossing one pixel of each tissue, less the TGC's per-row
        # gain (linear in depth, so it folds into the per-pixel loss), as nepers of gain.
        tgc_px = 2.0 * tm.parenchyma_attenuation * f_mhz * sy * 100.0 * tm.tgc
        att_px = 2.0 * alpha * f_mhz * sy * 100.0
        self._gain_px = _lut(-(att_px - tgc_px) * _LN10_20)
        # Interfaces, indexed by (label above, label below): reflector amplitude, loss.
        kind = np.zeros((nl, nl), np.int64)
        tissue_l = np.arange(1, nl)
        kind[0, tissue_l] = kind[tissue_l, 0] = 1  # capsule (liver <-> outside)
        kind[np.ix_(tissue_l, tissue_l)] = 3  # tumour rim by default
        vs = np.arange(Label.VESSEL, nl)
        kind[np.ix_(vs, [Label.PARENCHYMA, Label.TUMOUR])] = 2  # vessel wall
        kind[np.ix_([Label.PARENCHYMA, Label.TUMOUR], vs)] = 2
        np.fill_diagonal(kind, 0)
        refl = np.array([0.0, tm.capsule, tm.vessel_wall, tm.tumour_rim], np.float32)[kind]
        loss = np.array([0.0, tm.capsule_loss_db, tm.wall_loss_db, tm.rim_loss_db],
                        np.float32)[kind] * 2.0
        # PSF: one axial kernel, a few lateral ones blended row by row.
        self._k_ax = _gauss(tm.axial_sigma / sy)[:, None]
        depth = np.arange(h) * sy
        w_lat = tm.lateral_sigma * np.sqrt(1 + ((depth - tm.focus_depth) / tm.rayleigh_range) ** 2)
        levels = np.linspace(w_lat.min(), w_lat.max(), n_lateral)
        if n_lateral > 1:
            pos = np.interp(w_lat, levels, np.arange(n_lateral))
        else:
            pos = np.zeros(h)
        wts = np.maximum(0.0, 1.0 - np.abs(pos[:, None] - np.arange(n_lateral)[None]))
        # A row takes at most two kernels: filter each only over the rows it weighs.
        self._lateral = []
        for i, s in enumerate(levels):
            rows = np.flatnonzero(wts[:, i] > 0)
            if len(rows):
                r0, r1 = int(rows[0]), int(rows[-1]) + 1
                self._lateral.append((_gauss(s / sx)[None, :], r0, r1,
                                      wts[r0:r1, i : i + 1].astype(np.float32)))
        self._gap = max(k.shape[1] // 2 for k, *_ in self._lateral)
        self._k_couple = _gauss(levels[0] / sx)[None, :]
        # Mean envelope of unit parenchyma at the focus: the 0 dB reference.
        k_f = _gauss(tm.lateral_sigma / sx)
        var = 2.0 / 12.0 * float((self._k_ax**2).sum() * (k_f**2).sum())
        ref = np.sqrt(var * np.pi / 4.0)  # Rayleigh mean = sigma sqrt(pi/2)
        # `ref` is for I/Q uniform on [-1/2, 1/2); the scatterers are int16 I/Q (uniform
        # on [-2^15, 2^15)) times the echogenicity, 2^16 times larger.
        unit = 65536.0
        self._packed = nl <= 16  # (above, below) pairs fit one uint8: a cv2.LUT each
        if self._packed:
            pair = np.zeros((16, 16), np.float32)
            pair[:nl, :nl] = refl * (ref * 4.0 * unit)
            self._refl = pair.ravel()
            pair = np.zeros((16, 16), np.float32)
            pair[:nl, :nl] = -loss * _LN10_20
            self._loss = pair.ravel()
        else:
            self._refl = refl * np.float32(ref * 4.0 * unit)
            self._loss = (-loss * _LN10_20).astype(np.float32)
        # Display: img = 255 / DR * (20 log10(env) - lo) with env = c * x, where x is the
        # raw envelope times the gain (plus noise / c); as a * ln(x) + b.
        c = 10.0 ** (tm.gain_db / 20.0) / (ref * unit)
        lo = -tm.level * tm.dynamic_range_db
        self._a = 255.0 / tm.dynamic_range_db / _LN10_20
        self._b = 255.0 / tm.dynamic_range_db * (20.0 * np.log10(c) - lo)
        # Below x_min the grey level is < 0.5 (i.e. 0): the floor keeps ln finite.
        self._x_min = np.float32(np.exp((0.5 - self._b) / self._a))
        # A fixed noise floor (seeded, so frames stay deterministic), at `noise_db`.
        idx = np.stack(np.meshgrid(np.arange(w), np.arange(h), [-1]), -1).reshape(-1, 3)
        hn = hash_cells(idx.astype(np.int32), self._key32 ^ 0x5EED)
        n = hn.view(np.int16).reshape(-1, 2).astype(np.float32) / np.float32(unit)
        noise = np.hypot(n[:, 0], n[:, 1]) * (10 ** (tm.noise_db / 20) * 2.0)
        self._noise = (noise.reshape(h, w) / c).astype(np.float32)

    def _pairs(self, labels: np.ndarray) -> np.ndarray | None:
        """(h-1, w) uint8 (above, below) pair codes when they fit one byte, else None."""
        if not self._packed:
            return None
        idx = np.left_shift(labels[:-1], 4)
        idx |= labels[1:]
        return idx

    def _pair_table(self, table: np.ndarray, labels: np.ndarray, idx: np.ndarray | None,
                    rows: slice) -> np.ndarray:
        """Per-pixel value of an (above, below) table over pair rows `rows`."""
        if idx is not None:
            return cv2.LUT(idx[rows], table)
        return table[labels[:-1][rows], labels[1:][rows]]

    def _field(self, labels: np.ndarray, preop: np.ndarray) -> np.ndarray:
        """(h, 2 w + gap) float32: I scatterers in columns [0, w), Q in the last w, zero
        between (a gap as wide as the widest lateral kernel's radius, so one filter call
        serves both planes exactly as two zero-padded ones would)."""
        h, w = self.shape
        amp = cv2.LUT(labels, self._echo)
        bad = np.isnan(preop[..., 0])
        if bad.any():
            amp[bad] = 0.0
        # floor(p / cell) as round(p / cell - 1/2), in one pass (NaN cells get amp 0).
        cells = cv2.addWeighted(preop, 1.0 / self.tissue.scatterer_cell, preop, 0.0, -0.5,
                                dtype=cv2.CV_32S)
        hs = hash_cells(cells, self._key32).view(np.int32)
        field = np.empty((h, 2 * w + self._gap), np.float32)
        field[:, w : w + self._gap] = 0.0
        # The hash's low and high 16 bits as signed I and Q, times the echogenicity.
        lo = np.left_shift(hs, 16)
        lo >>= 16
        cv2.multiply(lo, amp, dst=field[:, :w], dtype=cv2.CV_32F)
        cv2.multiply(hs >> 16, amp, dst=field[:, w + self._gap :], dtype=cv2.CV_32F)
        return field

    def scatterers(self, labels: np.ndarray, preop: np.ndarray) -> np.ndarray:
        """(h, w, 2) float32 I/Q scatterer amplitudes from labels and preop points (m).

        Units: the I/Q values of each cell are uniform on [-2^15, 2^15), times the
        tissue's echogenicity; zero where the label is background or `preop` is NaN.
        """
        w = self.shape[1]
        field = self._field(labels, preop)
        return np.stack([field[:, :w], field[:, w + self._gap :]], axis=-1)

    def render(self, labels: np.ndarray, preop: np.ndarray, coupled_cols: np.ndarray) -> np.ndarray:
        """B-mode image.

        Args:
            labels: (h, w) uint8 label image.
            preop: (h, w, 3) float32 preop point of each pixel, m (NaN where unknown).
            coupled_cols: (w,) bool elements in acoustic contact.

        Returns:
            (h, w) uint8 B-mode image.
        """
        h, w = self.shape
        field = self._field(labels, preop)
        # Coherent specular reflectors where the label changes down the beam.
        idx = self._pairs(labels)
        field[1:, :w] += self._pair_table(self._refl, labels, idx, slice(None))
        f = cv2.filter2D(field, -1, self._k_ax, borderType=cv2.BORDER_CONSTANT)
        acc = np.zeros_like(f)
        for k, r0, r1, wt in self._lateral:
            g = cv2.filter2D(f[r0:r1], -1, k, borderType=cv2.BORDER_CONSTANT)
            g *= wt
            acc[r0:r1] += g
        env = cv2.magnitude(acc[:, :w], acc[:, w + self._gap :])
        # Gain down each beam, in nepers: TGC less the tissue losses and the interface
        # losses above each pixel (exclusive: a pixel is lit by what is above it); row 0
        # carries the element's coupling (dark where uncoupled, edge softened by the PSF).
        g = np.empty((h, w), np.float32)
        if coupled_cols.all():
            g[0] = 0.0
        else:
            couple = cv2.filter2D(coupled_cols.astype(np.float32)[None, :], -1, self._k_couple,
                                  borderType=cv2.BORDER_REPLICATE)
            g[0] = np.log(np.maximum(couple[0], np.float32(1e-12)))
        cv2.LUT(labels[:-1], self._gain_px, dst=g[1:])
        if h > 2:
            g[2:] += self._pair_table(self._loss, labels, idx, slice(0, h - 2))
        s = cv2.integral(g, sdepth=cv2.CV_64F)  # column sums as differences of the 2-D one
        np.subtract(s[1:, 1:], s[1:, :-1], out=g, casting="same_kind")
        env *= cv2.exp(g)
        env += self._noise
        np.maximum(env, self._x_min, out=env)
        return cv2.convertScaleAbs(cv2.log(env), alpha=self._a, beta=self._b - 0.5)
