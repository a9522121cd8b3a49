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


_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xC2B2AE3D27D4EB4F)
_M3 = np.uint64(0x165667B19E3779F9)
_F1 = np.uint64(0xBF58476D1CE4E5B9)
_F2 = np.uint64(0x94D049BB133111EB)


def hash_cells(cells: np.ndarray, key: int) -> np.ndarray:
    """(P,) uint64 splitmix64 hash of (P, 3) int64 lattice cells mixed with `key`."""
    c = cells.astype(np.uint64)
    h = c[:, 0] * _M1 ^ c[:, 1] * _M2 ^ c[:, 2] * _M3 ^ np.uint64(key)
    h ^= h >> np.uint64(30)
    h *= _F1
    h ^= h >> np.uint64(27)
    h *= _F2
    h ^= h >> np.uint64(31)
    return h


class BModeSynthesizer:
    """Precomputed kernels and lookup tables for one image geometry and tissue model.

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
        h, w = shape
        sx, sy = float(scale[0]), float(scale[1])
        tm = tissue
        nl = Label.VESSEL + n_vessels
        echo = np.zeros(nl, np.float32)
        echo[Label.PARENCHYMA] = 1.0
        echo[Label.TUMOUR] = tm.tumour_echo
        echo[Label.VESSEL:] = tm.vessel_echo
        self._echo = echo
        f_mhz = tm.frequency * 1e-6
        alpha = np.zeros(nl)  # background: no tissue, nothing comes back anyway
        alpha[Label.PARENCHYMA] = tm.parenchyma_attenuation
        alpha[Label.TUMOUR] = tm.tumour_alpha
        alpha[Label.VESSEL:] = tm.blood_attenuation
        # Round-trip dB lost crossing one pixel of each tissue.
        self._att_px = (2.0 * alpha * f_mhz * sy * 100.0).astype(np.float32)
        # Interfaces, indexed by (label above, label below): reflector amplitude, loss.
        kind = np.zeros((nl, nl), np.int64)
        tissue_l = np.arange(1, nl)
        kind[0, tissue_l] = kind[tissue_l, 0] = 1  # capsule (liver <-> outside)
        kind[np.ix_(tissue_l, tissue_l)] = 3  # tumour rim by default
        vs = np.arange(Label.VESSEL, nl)
        kind[np.ix_(vs, [Label.PARENCHYMA, Label.TUMOUR])] = 2  # vessel wall
        kind[np.ix_([Label.PARENCHYMA, Label.TUMOUR], vs)] = 2
        np.fill_diagonal(kind, 0)
        self._refl = np.array([0.0, tm.capsule, tm.vessel_wall, tm.tumour_rim],
                              np.float32)[kind]
        self._loss = np.array([0.0, tm.capsule_loss_db, tm.wall_loss_db, tm.rim_loss_db],
                              np.float32)[kind] * 2.0
        # PSF: one axial kernel, a few lateral ones blended row by row.
        self._k_ax = _gauss(tm.axial_sigma / sy)
        depth = np.arange(h) * sy
        w_lat = tm.lateral_sigma * np.sqrt(1 + ((depth - tm.focus_depth) / tm.rayleigh_range) ** 2)
        levels = np.linspace(w_lat.min(), w_lat.max(), n_lateral)
        self._k_lat = [_gauss(s / sx) for s in levels]
        if n_lateral > 1:
            pos = np.interp(w_lat, levels, np.arange(n_lateral))
        else:
            pos = np.zeros(h)
        wts = np.maximum(0.0, 1.0 - np.abs(pos[:, None] - np.arange(n_lateral)[None]))
        self._blend = [wts[:, i : i + 1].astype(np.float32) for i in range(n_lateral)]
        # Mean envelope of unit parenchyma at the focus: the 0 dB reference.
        k_f = _gauss(tm.lateral_sigma / sx)
        var = 2.0 / 12.0 * float((self._k_ax**2).sum() * (k_f**2).sum())
        self._ref = np.sqrt(var * np.pi / 4.0)  # Rayleigh mean = sigma sqrt(pi/2)
        tgc_db = 2.0 * tm.parenchyma_attenuation * f_mhz * depth * 100.0 * tm.tgc + tm.gain_db
        self._tgc_db = tgc_db.astype(np.float32)[:, None]
        # A fixed noise floor (seeded, so frames stay deterministic), at `noise_db`.
        idx = np.stack(np.meshgrid(np.arange(w), np.arange(h), [-1]), -1).reshape(-1, 3)
        hn = hash_cells(idx.astype(np.int64), self.key ^ 0x5EED)
        n = self._uniform_pair(hn)
        self._noise = (np.hypot(n[0], n[1]) * (10 ** (tm.noise_db / 20) * 2.0)).reshape(h, w)
        self._noise = self._noise.astype(np.float32)

    @staticmethod
    def _uniform_pair(hh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = (hh & np.uint64(0xFFFFFF)).astype(np.float32) * np.float32(2.0**-24) - 0.5
        b = (hh >> np.uint64(40)).astype(np.float32) * np.float32(2.0**-24) - 0.5
        return a, b

    def scatterers(self, labels: np.ndarray, preop: np.ndarray) -> np.ndarray:
        """(h, w, 2) float32 I/Q scatterer amplitudes from labels and preop points (m)."""
        h, w = self.shape
        out = np.zeros((h * w, 2), np.float32)
        amp = self._echo[labels].ravel()
        live = np.flatnonzero((amp > 0) & np.isfinite(preop[..., 0]).ravel())
        if len(live):
            cells = np.floor(preop.reshape(-1, 3)[live] / self.tissue.scatterer_cell)
            a, b = self._uniform_pair(hash_cells(cells.astype(np.int64), self.key))
            out[live, 0] = a * amp[live]
            out[live, 1] = b * amp[live]
        return out.reshape(h, w, 2)

    def render(self, labels: np.ndarray, preop: np.ndarray, coupled_cols: np.ndarray) -> np.ndarray:
        """B-mode image.

        Args:
            labels: (h, w) uint8 label image.
            preop: (h, w, 3) preop point of each pixel, m (NaN where unknown).
            coupled_cols: (w,) bool elements in acoustic contact.

        Returns:
            (h, w) uint8 B-mode image.
        """
        tm = self.tissue
        field = self.scatterers(labels, preop)
        # Coherent specular reflectors where the label changes down the beam.
        up, down = labels[:-1], labels[1:]
        refl = self._refl[up, down] * self._ref * 4.0
        field[1:, :, 0] += refl
        f = cv2.sepFilter2D(field, -1, np.ones(1, np.float32), self._k_ax,
                            borderType=cv2.BORDER_CONSTANT)
        acc = None
        for k, wt in zip(self._k_lat, self._blend, strict=True):
            g = cv2.sepFilter2D(f, -1, k, np.ones(1, np.float32), borderType=cv2.BORDER_CONSTANT)
            g *= wt[:, :, None]
            acc = g if acc is None else acc + g
        env = cv2.magnitude(acc[..., 0], acc[..., 1]) / np.float32(self._ref)
        # Attenuation down each beam: tissue losses and interface losses above each pixel.
        loss = self._att_px[labels]
        loss[1:] += self._loss[up, down]
        cum = np.cumsum(loss, axis=0) - loss  # exclusive: a pixel is lit by what is above it
        gain_db = self._tgc_db - cum
        couple = coupled_cols.astype(np.float32)[None, :]
        if not coupled_cols.all():
            couple = cv2.sepFilter2D(couple, -1, self._k_lat[0], np.ones(1, np.float32),
                                     borderType=cv2.BORDER_REPLICATE)
        env = env * np.power(np.float32(10.0), gain_db / np.float32(20.0)) * couple
        env += self._noise
        db = 20.0 * np.log10(np.maximum(env, np.float32(1e-6)))
        lo = -tm.level * tm.dynamic_range_db
        img = (db - lo) * np.float32(255.0 / tm.dynamic_range_db)
        return np.clip(img, 0, 255).astype(np.uint8)
