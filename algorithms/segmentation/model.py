"""ONNX probe-segmentation models: their JSON description, loading, checking and inference.

A model is two files side by side: `NAME.onnx`, a network with one input of shape
(1, 3, H, W) float32 (RGB, `(pixel * scale - mean) / std` per channel) and one output of
shape (1, C, H, W) float32 class logits, and `NAME.json`:

    {"format": "lustwin-seg-model", "version": 1,
     "input": {"name": "image", "width": W, "height": H, "layout": "NCHW",
               "channels": "RGB", "scale": 1/255, "mean": [3], "std": [3]},
     "output": {"name": "logits", "kind": "logits"},
     "classes": ["background", "head", "shaft"]}       (any order, these three names)

An image of any size is resized to W x H, and the logits are upsampled back bilinearly
before the per-pixel decision, so mask edges fall between the network's pixels. A second,
head-refinement network (`algorithms.segmentation.refine`, on by default) then segments a
head-aligned crop of the full-resolution image: its sub-pixel outline is
`ProbeMasks.head_contour` and replaces the head mask inside the crop.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

MODEL_FORMAT = "lustwin-seg-model"
MODEL_VERSION = 1
CLASSES = ("background", "head", "shaft")
# The shipped model: scenes/ sits beside algorithms/ in the source tree and when installed.
DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "scenes" / "models" / "probe_seg.onnx"
DEFAULT_REFINE_MODEL = DEFAULT_MODEL.with_name("probe_head_refine.onnx")


class ModelError(ValueError):
    """A segmentation model that cannot be used; the message names the file and the fault."""


@dataclass(frozen=True, slots=True)
class HeadContour:
    """Sub-pixel outline of the probe head (the refinement pass).

    Attributes:
        points: (N, 2) ordered outline points, distorted image pixels (u, v).
        on_border: (N,) True where the outline is truncation (image border, the edge of the
            refinement crop), not the head's silhouette.
    """

    points: np.ndarray
    on_border: np.ndarray

    def __post_init__(self) -> None:
        if self.points.ndim != 2 or self.points.shape[1] != 2:
            raise ValueError(f"points must be (N, 2), got {self.points.shape}")
        if self.on_border.shape != (self.points.shape[0],):
            raise ValueError("on_border must be (N,)")


@dataclass(frozen=True, slots=True)
class ProbeMasks:
    """Segmentation of one image.

    Attributes:
        head: (H, W) bool probe-head pixels.
        shaft: (H, W) bool probe-shaft pixels (disjoint from `head`).
        labels: (H, W) uint8, 0 background, 1 head, 2 shaft.
        head_contour: the refined sub-pixel head outline, or None (no refinement pass, or
            it found no single head).
    """

    head: np.ndarray
    shaft: np.ndarray
    labels: np.ndarray
    head_contour: HeadContour | None = None

    @property
    def background(self) -> np.ndarray:
        """(H, W) bool: neither head nor shaft."""
        return self.labels == 0


@dataclass(frozen=True, slots=True)
class ModelDescription:
    """What the JSON beside an ONNX model says about its interface."""

    input_name: str
    output_name: str
    width: int
    height: int
    scale: float
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    classes: tuple[str, ...]
    meta: dict


def read_description(json_path: Path) -> ModelDescription:
    """Parse and check a model's JSON description.

    Raises:
        ModelError: missing or unreadable file, wrong format, or a missing or bad field.
    """
    p = Path(json_path)
    if not p.is_file():
        raise ModelError(f"{p}: model description missing (every .onnx model needs its .json "
                         "beside it: input size, normalisation, class names)")
    try:
        d = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelError(f"{p}: not valid JSON ({e})") from e
    if not isinstance(d, dict) or d.get("format") != MODEL_FORMAT:
        raise ModelError(f"{p}: 'format' must be {MODEL_FORMAT!r}")
    if d.get("version") != MODEL_VERSION:
        raise ModelError(f"{p}: version {d.get('version')!r} not supported "
                         f"(expected {MODEL_VERSION})")
    try:
        inp, out = d["input"], d["output"]
        w, h = int(inp["width"]), int(inp["height"])
        mean = tuple(float(v) for v in inp["mean"])
        std = tuple(float(v) for v in inp["std"])
        scale = float(inp.get("scale", 1 / 255.0))
        classes = tuple(str(c) for c in d["classes"])
        names = str(inp["name"]), str(out["name"])
        layout, channels = inp.get("layout", "NCHW"), inp.get("channels", "RGB")
    except (KeyError, TypeError, ValueError) as e:
        raise ModelError(f"{p}: missing or malformed field ({e!r})") from e
    if layout != "NCHW" or channels != "RGB":
        raise ModelError(f"{p}: input must be NCHW RGB, got {layout} {channels}")
    if w < 8 or h < 8 or len(mean) != 3 or len(std) != 3 or min(std) <= 0:
        raise ModelError(f"{p}: bad input size {w}x{h} or normalisation mean={mean} std={std}")
    if sorted(classes) != sorted(CLASSES):
        raise ModelError(f"{p}: classes must be {list(CLASSES)} (any order), got {list(classes)}")
    return ModelDescription(names[0], names[1], w, h, scale, mean, std, classes,  # type: ignore[arg-type]
                            d.get("training", {}))


class OnnxSegModel:
    """An ONNX segmentation network and its JSON description, run by onnxruntime on the CPU.

    Args:
        path: the .onnx file (its .json must sit beside it).
        threads: onnxruntime intra-op threads.

    Raises:
        ModelError: missing, corrupt or mismatched model or description (names the file).
    """

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        import onnxruntime as ort

        path = Path(path)
        self.path = path
        if not path.is_file():
            raise ModelError(f"{path}: segmentation model not found")
        self.description = desc = read_description(path.with_suffix(".json"))
        so = ort.SessionOptions()
        so.intra_op_num_threads = max(1, int(threads))
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.log_severity_level = 3
        try:
            self._session = ort.InferenceSession(str(path), so,
                                                 providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            raise ModelError(f"{path}: cannot load the ONNX model ({type(e).__name__}: "
                             f"{str(e).strip()[:300]})") from e
        self._check_io(desc)
        self._mean = (np.asarray(desc.mean, np.float32) / desc.scale).reshape(1, 1, 3)
        self._inv_std = (desc.scale / np.asarray(desc.std, np.float32)).reshape(1, 1, 3)
        self._idx = [desc.classes.index(c) for c in CLASSES]

    def _check_io(self, desc: ModelDescription) -> None:
        ins, outs = self._session.get_inputs(), self._session.get_outputs()
        if len(ins) != 1 or len(outs) != 1:
            raise ModelError(f"{self.path}: needs one input and one output, has "
                             f"{len(ins)} and {len(outs)}")
        i, o = ins[0], outs[0]
        if (i.name, o.name) != (desc.input_name, desc.output_name):
            raise ModelError(f"{self.path}: input/output named {i.name!r}/{o.name!r}, the JSON "
                             f"says {desc.input_name!r}/{desc.output_name!r}")
        want_in = [1, 3, desc.height, desc.width]
        if len(i.shape) != 4 or any(isinstance(a, int) and a != b
                                    for a, b in zip(i.shape, want_in, strict=True)):
            raise ModelError(f"{self.path}: input shape {i.shape} does not match the JSON's "
                             f"{want_in}")
        n = len(desc.classes)
        if len(o.shape) != 4 or (isinstance(o.shape[1], int) and o.shape[1] != n):
            raise ModelError(f"{self.path}: output shape {o.shape} does not give {n} class "
                             f"logits {list(desc.classes)}")
        if i.type != "tensor(float)" or o.type != "tensor(float)":
            raise ModelError(f"{self.path}: input and output must be float32 tensors")
        # A dry run catches graphs whose declared shapes lie.
        x = np.zeros((1, 3, desc.height, desc.width), np.float32)
        try:
            y = self._session.run(None, {desc.input_name: x})[0]
        except Exception as e:
            raise ModelError(f"{self.path}: the model fails on a {want_in} input ({e})") from e
        if y.shape != (1, n, desc.height, desc.width):
            raise ModelError(f"{self.path}: output shape {y.shape}, expected "
                             f"{(1, n, desc.height, desc.width)}")

    def run(self, small: np.ndarray) -> np.ndarray:
        """(3, h, w) float32 logits of background, head, shaft of an (h, w, 3) uint8 RGB image
        already at the network's input size."""
        d = self.description
        x = (small.astype(np.float32) - self._mean) * self._inv_std
        x = np.ascontiguousarray(x.transpose(2, 0, 1)[None])
        return self._session.run(None, {d.input_name: x})[0][0][self._idx]


class Segmenter:
    """Runs an ONNX probe-segmentation model with onnxruntime on the CPU.

    Args:
        model_path: the .onnx file (its .json must sit beside it); the shipped model if None.
        threads: onnxruntime intra-op threads.
        single_head: keep only the largest connected blob of head pixels (a probe has one
            head; LUP refuses a mask of several blobs), the rest becomes background.
        refine_model: the head-refinement network (`algorithms.segmentation.refine`), run on
            a head-aligned crop of the full image to give `ProbeMasks.head_contour`; the
            shipped one by default, None to skip the second pass.

    Raises:
        ModelError: missing, corrupt or mismatched model or description (names the file).
    """

    def __init__(self, model_path: str | Path | None = None, threads: int = 1,
                 single_head: bool = True,
                 refine_model: str | Path | None = DEFAULT_REFINE_MODEL) -> None:
        self.single_head = bool(single_head)
        self._net = OnnxSegModel(model_path if model_path is not None else DEFAULT_MODEL,
                                 threads)
        self.path = self._net.path
        self.description = self._net.description
        self.refiner = None
        if refine_model is not None:
            from algorithms.segmentation.refine import HeadRefiner

            self.refiner = HeadRefiner(refine_model, threads)

    def logits(self, image: np.ndarray) -> np.ndarray:
        """(3, h, w) float32 logits of background, head, shaft at the network's size.

        Args:
            image: (H, W, 3) uint8 RGB laparoscope image, any size.
        """
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
        d = self.description
        return self._net.run(_resize_to(img, d.width, d.height))

    def segment(self, image: np.ndarray) -> ProbeMasks:
        """Head, shaft and background masks of an (H, W, 3) uint8 RGB image, at its size."""
        h, w = image.shape[:2]
        bg, head, shaft = self.logits(image)
        # Margins of each probe class over the best other class: positive where it wins.
        # Upsampling two margins (not three logits and an argmax) halves the full-size work,
        # and only the window around the probe is upsampled.
        margins = np.stack([head - np.maximum(bg, shaft), shaft - np.maximum(bg, head)], -1)
        labels = np.zeros((h, w), np.uint8)
        box = _probe_box(np.maximum(margins[..., 0], margins[..., 1]) > 0, w, h)
        if box is not None:
            x0, y0, x1, y1 = box
            up = _upsample_window(margins, w, h, box)
            win_head = up[..., 0] > 0
            if self.single_head:
                win_head = _largest_blob(win_head)
            win_shaft = (up[..., 1] > 0) & ~win_head
            labels[y0:y1, x0:x1] = win_head + 2 * win_shaft.astype(np.uint8)
        contour = None
        if self.refiner is not None and box is not None:
            contour, footprint = self.refiner.refine(image, labels == 1)
            if contour is not None:
                # The refined head replaces the first pass's inside the crop (work on the
                # crop's bounding window only).
                x0 = max(0, int(np.floor(footprint[:, 0].min())))
                y0 = max(0, int(np.floor(footprint[:, 1].min())))
                x1 = min(w, int(np.ceil(footprint[:, 0].max())) + 1)
                y1 = min(h, int(np.ceil(footprint[:, 1].max())) + 1)
                if x1 > x0 and y1 > y0:
                    o = np.array([x0, y0], np.float64)
                    head = _fill(contour.points - o, (y1 - y0, x1 - x0))
                    inside = _fill(footprint - o, (y1 - y0, x1 - x0))
                    win = labels[y0:y1, x0:x1]
                    win[(win == 1) & inside & ~head] = 0
                    win[head & inside] = 1
        return ProbeMasks(labels == 1, labels == 2, labels, contour)


def _fill(polygon: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool pixels whose centres lie inside a sub-pixel (N, 2) polygon (u, v)."""
    out = np.zeros(shape, np.uint8)
    cv2.fillPoly(out, [np.round(polygon * 16).astype(np.int32)], 1, lineType=cv2.LINE_8,
                 shift=4)
    return out.view(bool)


def _largest_blob(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: the largest 8-connected blob of `mask` (all of it if at most one)."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=8)
    if n <= 2:
        return mask
    return lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


def _resize_to(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """Area-average `img` to (w, h); an exact integer pre-shrink first takes OpenCV's fast
    path (960x540 -> 320x180 -> 320x176 costs half of one direct non-integer step)."""
    H, W = img.shape[:2]
    k = min(W // w, H // h)
    if k >= 2 and W % k == 0 and H % k == 0 and (W // k, H // k) != (w, h):
        img = cv2.resize(img, (W // k, H // k), interpolation=cv2.INTER_AREA)
        H, W = img.shape[:2]
    if (W, H) == (w, h):
        return img
    shrink = W > w or H > h
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def _probe_box(low: np.ndarray, w: int, h: int, margin: int = 2
               ) -> tuple[int, int, int, int] | None:
    """Full-size window (x0, y0, x1, y1) covering the network pixels where a probe class
    wins, grown by `margin` network pixels; None when there are none."""
    rows, cols = np.nonzero(low.any(1))[0], np.nonzero(low.any(0))[0]
    if len(rows) == 0:
        return None
    lh, lw = low.shape
    sx, sy = w / lw, h / lh
    x0 = max(0, int(np.floor((cols[0] - margin) * sx)))
    x1 = min(w, int(np.ceil((cols[-1] + 1 + margin) * sx)))
    y0 = max(0, int(np.floor((rows[0] - margin) * sy)))
    y1 = min(h, int(np.ceil((rows[-1] + 1 + margin) * sy)))
    return x0, y0, x1, y1


def _upsample_window(low: np.ndarray, w: int, h: int, box: tuple[int, int, int, int]
                     ) -> np.ndarray:
    """The window `box` of `cv2.resize(low, (w, h), INTER_LINEAR)`, computed alone: output
    pixel x samples the input at (x + 0.5) * lw / w - 0.5 (pixel centres aligned)."""
    x0, y0, x1, y1 = box
    lh, lw = low.shape[:2]
    ax, ay = lw / w, lh / h
    M = np.array([[ax, 0.0, (x0 + 0.5) * ax - 0.5], [0.0, ay, (y0 + 0.5) * ay - 0.5]])
    return cv2.warpAffine(low, M, (x1 - x0, y1 - y0),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


@functools.lru_cache(maxsize=4)
def _cached(path: str, threads: int) -> Segmenter:
    return Segmenter(path, threads)


def segment(image: np.ndarray, model: str | Path | None = None, threads: int = 1
            ) -> ProbeMasks:
    """Segment the probe in an (H, W, 3) uint8 RGB image with the shipped or a given model,
    then refine the head with the shipped head-refinement model.

    The models are loaded once per (path, threads) and kept.

    Returns:
        ProbeMasks with (H, W) bool `head`, `shaft`, `background`, uint8 `labels` and the
        sub-pixel `head_contour` (None when the refinement finds no single head).
    """
    path = str(Path(model).resolve()) if model is not None else str(DEFAULT_MODEL)
    return _cached(path, int(threads)).segment(image)
