"""The two semi-synthetic data pipelines of thesis 2.3.3 as map-style datasets.

Both have `__len__` and `__getitem__` and return dicts of numpy arrays, so a
`torch.utils.data.DataLoader` takes them as they are (this module never imports torch).
Item `i` is drawn from `SeedSequence(seed, (i,))`: the same index gives the same sample.
Both can `export` what they generate as a lustwin-seg dataset (scenarios.seg.generate).

- `CutPasteDataset` (2.3.3.1): cut a probe out of a frame by its mask, scale, rotate and
  move it, and composite it onto a background frame with a feathered (Gaussian-smoothed)
  alpha matte; returns the image and its label map.
- `HeadRenderDataset` (2.3.3.2): render the probe head alone with the twin at a sampled
  5-DoF pose (tip in the cam frame, axis), with the sampled material and lighting, and
  composite it onto a background; returns image, label map, pose and intrinsics.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from scenarios.seg.format import FORMAT, FORMAT_VERSION, LABELS, load_manifest, read_frame
from scenarios.seg.generate import Appearance, _postprocess, patient_for
from twin.camera import CameraIntrinsics
from twin.config import SceneConfig
from twin.render import LaparoscopeRenderer
from twin.sim import Twin
from twin.transforms import inv_T, make_T

Item = dict[str, np.ndarray]


def _rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))


def _fit_background(bg: np.ndarray, wh: tuple[int, int], rng: np.random.Generator
                    ) -> np.ndarray:
    """A random crop of `bg` of the aspect of `wh`, resized to `wh` and maybe flipped."""
    h, w = bg.shape[:2]
    s = rng.uniform(0.7, 1.0)
    cw, ch = min(w, round(s * h * wh[0] / wh[1])), round(s * h)
    cw, ch = max(cw, 8), max(min(ch, h), 8)
    x0, y0 = rng.integers(0, w - cw + 1), rng.integers(0, h - ch + 1)
    out = cv2.resize(bg[y0:y0 + ch, x0:x0 + cw], wh, interpolation=cv2.INTER_AREA)
    if rng.random() < 0.5:
        out = out[:, ::-1]
    return np.ascontiguousarray(out)


def composite(fg: np.ndarray, alpha: np.ndarray, bg: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 `alpha * fg + (1 - alpha) * bg` with alpha (H, W) in [0, 1]."""
    a = alpha[..., None].astype(np.float32)
    out = a * fg.astype(np.float32) + (1 - a) * bg.astype(np.float32)
    return (out + 0.5).astype(np.uint8)


def feathered_alpha(mask: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W) float32 alpha matte: the mask smoothed by a Gaussian of `sigma` px (boundary
    smoothing), its 0.5 level on the mask edge."""
    a = mask.astype(np.float32)
    return cv2.GaussianBlur(a, (0, 0), sigma) if sigma > 0 else a


class _Exportable:
    def __len__(self) -> int:  # pragma: no cover - overridden
        raise NotImplementedError

    def __getitem__(self, index: int) -> Item:  # pragma: no cover - overridden
        raise NotImplementedError

    def _entry(self, item: Item) -> dict[str, Any]:
        return {}

    def export(self, out_dir: Path, n: int | None = None, progress: bool = True) -> Path:
        """Write items 0..n-1 (default all) as a lustwin-seg dataset; returns manifest.json.

        Items that carry a pose also record K, dist, tip_cam and axis_cam per frame.
        """
        out = Path(out_dir)
        (out / "images").mkdir(parents=True, exist_ok=True)
        (out / "masks").mkdir(parents=True, exist_ok=True)
        frames = []
        h = w = 0
        n = len(self) if n is None else min(int(n), len(self))
        for i in tqdm(range(n), desc=type(self).__name__, disable=not progress):
            item = self[i]
            h, w = item["mask"].shape
            name = f"{i:06d}.png"
            for sub, img in (("images", cv2.cvtColor(item["image"], cv2.COLOR_RGB2BGR)),
                             ("masks", item["mask"])):
                if not cv2.imwrite(str(out / sub / name), img):
                    raise OSError(f"could not write {out / sub / name}")
            frames.append({"image": f"images/{name}", "mask": f"masks/{name}",
                           "patient_seed": int(item.get("patient_seed", -1)),
                           "head_px": int((item["mask"] == 1).sum()),
                           "shaft_px": int((item["mask"] == 2).sum()), **self._entry(item)})
        manifest = {"format": FORMAT, "version": FORMAT_VERSION, "labels": list(LABELS),
                    "image_wh": [int(w), int(h)], "pipeline": type(self).__name__,
                    "frames": frames, "backgrounds": []}
        path = out / "manifest.json"
        path.write_text(json.dumps(manifest, indent=1, allow_nan=False))
        return path


class CutPasteDataset(_Exportable):
    """Probe instances cut by their masks and pasted onto backgrounds (thesis 2.3.3.1).

    Args:
        frames: (image (H, W, 3) uint8, labels (H, W) uint8) pairs with a visible probe.
        backgrounds: (h, w, 3) uint8 images; each is cropped and resized to the frame size.
        length: number of items.
        seed: root seed.
        scale: range of the instance's scale factor.
        max_rotate_deg: the instance is rotated by up to this angle about its centroid.
        feather_px: range of the Gaussian sigma of the alpha matte, pixels.
    """

    def __init__(self, frames: Sequence[tuple[np.ndarray, np.ndarray]],
                 backgrounds: Sequence[np.ndarray], length: int = 1000, seed: int = 0,
                 scale: tuple[float, float] = (0.75, 1.3), max_rotate_deg: float = 180.0,
                 feather_px: tuple[float, float] = (0.4, 1.2)) -> None:
        self.frames = [(np.asarray(i), np.asarray(m)) for i, m in frames
                       if np.count_nonzero(np.asarray(m))]
        self.backgrounds = [np.asarray(b) for b in backgrounds]
        if not self.frames or not self.backgrounds:
            raise ValueError("CutPasteDataset needs frames with a probe and backgrounds")
        self.length, self.seed = int(length), int(seed)
        self.scale, self.max_rotate_deg, self.feather_px = scale, max_rotate_deg, feather_px

    @classmethod
    def from_dataset(cls, root: Path, **kwargs: Any) -> CutPasteDataset:
        """Instances and backgrounds of a lustwin-seg dataset folder (all read into memory)."""
        man = load_manifest(root)
        frames = [read_frame(root, e) for e in man["frames"]]
        bgs = []
        for name in man["backgrounds"]:
            bgr = cv2.imread(str(Path(root) / name), cv2.IMREAD_COLOR)
            if bgr is None:
                raise OSError(f"{root}: cannot read {name}")
            bgs.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        return cls(frames, bgs or [f[0] for f in frames], **kwargs)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> Item:
        """{"image": (H, W, 3) uint8, "mask": (H, W) uint8 labels, "alpha": (H, W) float32}."""
        if not 0 <= index < self.length:
            raise IndexError(index)
        rng = _rng(self.seed, index)
        img, lab = self.frames[rng.integers(len(self.frames))]
        h, w = lab.shape
        bg = _fit_background(self.backgrounds[rng.integers(len(self.backgrounds))], (w, h), rng)
        ys, xs = np.nonzero(lab)
        c = (float(xs.mean()), float(ys.mean()))
        target = (rng.uniform(0.15, 0.85) * w, rng.uniform(0.15, 0.85) * h)
        M = cv2.getRotationMatrix2D(c, float(rng.uniform(-self.max_rotate_deg,
                                                         self.max_rotate_deg)),
                                    float(rng.uniform(*self.scale)))
        M[:, 2] += np.array(target) - np.array(c)
        fg = cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_LINEAR)
        out_lab = cv2.warpAffine(lab, M, (w, h), flags=cv2.INTER_NEAREST, borderValue=0)
        alpha = feathered_alpha(out_lab > 0, float(rng.uniform(*self.feather_px)))
        return {"image": composite(fg, alpha, bg), "mask": out_lab, "alpha": alpha}


class HeadRenderDataset(_Exportable):
    """The probe head rendered alone at sampled poses and composited (thesis 2.3.3.2).

    The twin hides the liver, the cavity and the shaft, places the laparoscope so that the
    head has the sampled pose in `cam`, randomises the probe material and the light, and
    renders RGB and the head mask; the head is composited onto a background with a
    feathered alpha, then blurred and noised like the generated frames.

    Args:
        backgrounds: (h, w, 3) uint8 images (probe-free laparoscope frames).
        length: number of items. seed: root seed.
        intrinsics: the rendered camera (default: the laparoscope at 480x270).
        depth: range of the tip depth along +z of `cam`, m.
        min_view_angle_deg: the head axis makes at least this angle with the tip's ray
            (end-on views hide the head's length).
        patient_seed: which twin scene to use (only its textures matter here).
    """

    def __init__(self, backgrounds: Sequence[np.ndarray], length: int = 1000, seed: int = 0,
                 intrinsics: CameraIntrinsics | None = None,
                 depth: tuple[float, float] = (0.05, 0.15), min_view_angle_deg: float = 35.0,
                 patient_seed: int = -1) -> None:
        self.backgrounds = [np.asarray(b) for b in backgrounds]
        if not self.backgrounds:
            raise ValueError("HeadRenderDataset needs background images")
        self.length, self.seed = int(length), int(seed)
        self.intrinsics = intrinsics or CameraIntrinsics.laparoscope(0.25)
        self.depth, self.min_view_angle = depth, np.deg2rad(min_view_angle_deg)
        self.patient_seed = patient_seed
        self._twin: Twin | None = None
        self._renderer: LaparoscopeRenderer | None = None

    def _scene(self) -> tuple[Twin, LaparoscopeRenderer, Appearance]:
        # Built on first use (and in each DataLoader worker) rather than at construction.
        if self._twin is None:
            self._twin = Twin(patient_for(self.patient_seed),
                              SceneConfig(intrinsics=self.intrinsics), seed=self.seed)
            r = LaparoscopeRenderer(self._twin, show_shaft=False)
            r.scene_option.geomgroup[:] = 0
            r.scene_option.geomgroup[1] = 1  # the head's geom group
            r.scene_option.flexgroup[:] = 0
            self._renderer = r
            self._look = Appearance(self._twin)
        assert self._renderer is not None
        return self._twin, self._renderer, self._look

    def __getstate__(self) -> dict:
        # A DataLoader worker gets the arguments and builds its own scene.
        state = self.__dict__.copy()
        state.update(_twin=None, _renderer=None)
        state.pop("_look", None)
        return state

    def __len__(self) -> int:
        return self.length

    def sample_pose(self, rng: np.random.Generator) -> np.ndarray:
        """(4, 4) T_cam_head: tip at a random pixel and depth, axis not end-on, random roll."""
        intr = self.intrinsics
        while True:
            u = rng.uniform(0.1, 0.9) * intr.width
            v = rng.uniform(0.1, 0.9) * intr.height
            ray = np.linalg.solve(intr.K, [u, v, 1.0])
            tip = rng.uniform(*self.depth) * ray / ray[2]
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            if abs(axis @ tip) / np.linalg.norm(tip) < np.cos(self.min_view_angle):
                break
        x = np.cross(axis, rng.normal(size=3))
        x /= np.linalg.norm(x)
        return make_T(np.column_stack([x, np.cross(axis, x), axis]), tip)

    def __getitem__(self, index: int) -> Item:
        """{"image": (H, W, 3) uint8, "mask": (H, W) uint8 (0 background, 1 head),
        "tip_cam": (3,) m, "axis_cam": (3,) unit, "pose": (6,) tip then axis (5 DoF),
        "T_cam_head": (4, 4), "K": (3, 3), "dist": (5,)}."""
        if not 0 <= index < self.length:
            raise IndexError(index)
        rng = _rng(self.seed, index)
        twin, rend, look = self._scene()
        look.randomise_materials(rng)
        T_cam_head = self.sample_pose(rng)
        twin.set_laparoscope_pose(twin.T_world_head() @ inv_T(T_cam_head))
        rgb = rend.render_rgb()
        head, _, _ = rend.render_masks_depth()
        intr = self.intrinsics
        bg = _fit_background(self.backgrounds[rng.integers(len(self.backgrounds))],
                             (intr.width, intr.height), rng)
        alpha = feathered_alpha(head, float(rng.uniform(0.3, 0.8)))
        image, _ = _postprocess(composite(rgb, alpha, bg), rng)
        T = twin.T_cam_head()  # the pose as rendered (equals the sample to rounding)
        return {"image": image, "mask": head.astype(np.uint8),
                "tip_cam": T[:3, 3].copy(), "axis_cam": T[:3, 2].copy(),
                "pose": np.concatenate([T[:3, 3], T[:3, 2]]), "T_cam_head": T,
                "K": intr.K, "dist": intr.dist.copy()}

    def _entry(self, item: Item) -> dict[str, Any]:
        return {k: np.asarray(item[k]).tolist() for k in ("K", "dist", "T_cam_head",
                                                          "tip_cam", "axis_cam")}

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer, self._twin = None, None
