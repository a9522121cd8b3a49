"""Train the probe-segmentation network on lustwin-seg datasets and export it to ONNX.

`lustwin train-seg --data DIR [DIR ...] --out scenes/models/probe_seg.onnx --minutes 24`
loads every frame of the datasets (scenarios.seg.generate) resized to the network input,
holds out the frames of the last patient seed for validation, and trains for a wall-clock
budget with the augmentations of thesis 3.3.4 (scenarios.seg.augment) on whole frames (or,
with a smaller --crop-wh, random crops mostly centred on the probe head), Adam with a cosine
learning-rate decay, and class-weighted cross entropy plus a soft Dice term on the head.
The best validation head IoU is kept and written as OUT (.onnx) and OUT with .json (input
size, normalisation, class names, how it was trained). torch is needed only here
(`pip install -e '.[train]'`).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from scenarios.seg.augment import AugmentOptions, augment_geometric, augment_photometric
from scenarios.seg.format import LABELS, load_manifest, read_frame

MODEL_FORMAT = "lustwin-seg-model"
MODEL_VERSION = 1
MEAN, STD = (0.5, 0.5, 0.5), (0.25, 0.25, 0.25)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", nargs="+", required=True, help="lustwin-seg dataset folder(s)")
    p.add_argument("--out", default="scenes/models/probe_seg.onnx", help="ONNX file to write")
    p.add_argument("--minutes", type=float, default=30.0, help="training wall-clock budget")
    p.add_argument("--input-wh", type=int, nargs=2, default=(320, 176),
                   help="network input width height (multiples of 16)")
    p.add_argument("--crop-wh", type=int, nargs=2, default=(320, 176),
                   help="training crop width height (multiples of 16)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-every", type=int, default=100, help="steps between validations")
    p.add_argument("--no-global-context", action="store_true",
                   help="leave out the image-level context branch (scenarios.seg.model)")
    p.add_argument("--val-frames", type=int, default=200, help="validation frames used")
    p.add_argument("--head-crops", action="store_true",
                   help="the data are head-aligned crops (python -m scenarios.seg.crops): "
                        "train the head-refinement network (rotations up to 8 deg, no "
                        "circular zoom-out; the crop geometry goes into the model's JSON)")


def resize_labels(labels: np.ndarray, wh: tuple[int, int]) -> np.ndarray:
    """(H, W) uint8 labels resized to `wh` by area-averaging each class and taking the argmax,
    so that the edges keep sub-pixel positions instead of nearest-neighbour jitter."""
    onehot = np.stack([labels == c for c in range(len(LABELS))], -1).astype(np.float32)
    small = cv2.resize(onehot, wh, interpolation=cv2.INTER_AREA)
    return small.argmax(-1).astype(np.uint8)


def load_frames(roots: list[Path], wh: tuple[int, int]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All frames of the datasets at `wh`: images (N, H, W, 3), labels (N, H, W), patient
    seeds (N,)."""
    ims, labs, seeds = [], [], []
    for root in roots:
        man = load_manifest(root)
        for e in man["frames"]:
            im, lab = read_frame(root, e)
            ims.append(cv2.resize(im, wh, interpolation=cv2.INTER_AREA))
            labs.append(resize_labels(lab, wh))
            seeds.append(e["patient_seed"])
    return np.stack(ims), np.stack(labs), np.asarray(seeds)


def normalise(images: np.ndarray) -> np.ndarray:
    """(N, H, W, 3) uint8 RGB -> (N, 3, H, W) float32 network input (MEAN, STD on [0, 1])."""
    x = images.astype(np.float32) * (1 / 255.0)
    x = (x - np.asarray(MEAN, np.float32)) / np.asarray(STD, np.float32)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


def _crops(images: np.ndarray, labels: np.ndarray, wh: tuple[int, int],
           rng: np.random.Generator, p_head: float = 0.7) -> tuple[np.ndarray, np.ndarray]:
    n, h, w = labels.shape
    cw, ch = wh
    ox, oy = np.empty(n, int), np.empty(n, int)
    for i in range(n):
        ys, xs = np.nonzero(labels[i] == 1)
        if len(xs) and rng.random() < p_head:
            k = rng.integers(len(xs))
            cx, cy = xs[k] + rng.integers(-cw // 4, cw // 4 + 1), ys[k] + rng.integers(
                -ch // 4, ch // 4 + 1)
        else:
            cx, cy = rng.integers(0, w), rng.integers(0, h)
        ox[i] = np.clip(cx - cw // 2, 0, w - cw)
        oy[i] = np.clip(cy - ch // 2, 0, h - ch)
    im = np.stack([images[i, oy[i]:oy[i] + ch, ox[i]:ox[i] + cw] for i in range(n)])
    lb = np.stack([labels[i, oy[i]:oy[i] + ch, ox[i]:ox[i] + cw] for i in range(n)])
    return im, lb


def iou_per_class(pred: np.ndarray, labels: np.ndarray) -> list[float]:
    """IoU of each class over a whole set of (N, H, W) label maps."""
    out = []
    for c in range(len(LABELS)):
        a, b = pred == c, labels == c
        union = np.count_nonzero(a | b)
        out.append(float(np.count_nonzero(a & b) / union) if union else 1.0)
    return out


def export_onnx(model, out: Path, wh: tuple[int, int], meta: dict) -> None:
    """Write `model` as a static-shape ONNX file and its JSON description beside it."""
    import torch

    model.eval()
    x = torch.zeros(1, 3, wh[1], wh[0])
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(model, x, str(out), input_names=["image"], output_names=["logits"],
                      opset_version=17, dynamo=False)
    desc = {"format": MODEL_FORMAT, "version": MODEL_VERSION, "onnx": out.name,
            "input": {"name": "image", "width": wh[0], "height": wh[1], "layout": "NCHW",
                      "channels": "RGB", "scale": 1 / 255.0, "mean": list(MEAN),
                      "std": list(STD)},
            "output": {"name": "logits", "kind": "logits"}, "classes": list(LABELS),
            "training": meta}
    out.with_suffix(".json").write_text(json.dumps(desc, indent=1))


def run(args: argparse.Namespace) -> int:
    import torch

    from scenarios.seg.model import WIDTHS, build_model

    t_start = time.perf_counter()
    torch.set_num_threads(args.threads)
    # OpenCV's own pool would compete with torch's threads on a small shared machine.
    cv2.setNumThreads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    wh, cwh = tuple(args.input_wh), tuple(args.crop_wh)
    if any(v % 16 for v in (*wh, *cwh)):
        print("train-seg: --input-wh and --crop-wh must be multiples of 16")
        return 2
    roots = [Path(d) for d in args.data]
    images, labels, seeds = load_frames(roots, wh)
    val_seed = int(seeds.max())
    tr, va = np.nonzero(seeds != val_seed)[0], np.nonzero(seeds == val_seed)[0]
    if len(tr) == 0 or len(va) == 0:
        print("train-seg: the data need at least two patient seeds (the last is validation)")
        return 2
    # A fixed subset keeps each validation to a few seconds.
    va = np.sort(rng.choice(va, min(len(va), args.val_frames), replace=False))
    print(f"loaded {len(images)} frames in {time.perf_counter() - t_start:.0f} s: "
          f"{len(tr)} train, {len(va)} validation (patient seed {val_seed})", flush=True)
    val_x = torch.from_numpy(normalise(images[va]))
    model = build_model(global_context=not args.no_global_context
                        ).to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=1e-5)
    weights = torch.tensor([1.0, 2.0, 2.0])
    budget = 60.0 * args.minutes
    t0 = time.perf_counter()
    best, best_state, step, history = -1.0, None, 0, []
    aug = AugmentOptions()
    crop_meta = None
    if args.head_crops:
        aug = AugmentOptions(max_rotate_deg=8.0, p_zoom_out=0.0, p_crop=0.2)
        opts = load_manifest(roots[0]).get("options", {})
        crop_meta = {"target_width_px": float(opts.get("target_width_px", 32.0)),
                     "margin_px": float(opts.get("margin_px", 10.0))}

    def validate() -> list[float]:
        model.eval()
        with torch.no_grad():
            pred = np.concatenate([model(val_x[i:i + 32]).argmax(1).numpy()
                                   for i in range(0, len(val_x), 32)])
        model.train()
        return iou_per_class(pred, labels[va])

    model.train()
    while True:
        frac = (time.perf_counter() - t0) / budget
        if frac >= 1.0:
            break
        for g in opt.param_groups:
            g["lr"] = args.lr * 0.5 * (1 + np.cos(np.pi * min(frac, 1.0)))
        idx = rng.choice(tr, args.batch)
        # Photometric changes after cropping: the same draws on a third of the pixels.
        im, lb = augment_geometric(images[idx], labels[idx], rng, aug)
        im, lb = _crops(im, lb, cwh, rng)
        im = augment_photometric(im, rng, aug)
        x = torch.from_numpy(normalise(im)).contiguous(memory_format=torch.channels_last)
        y = torch.from_numpy(lb.astype(np.int64))
        logits = model(x)
        ce = torch.nn.functional.cross_entropy(logits, y, weight=weights)
        p_head = logits.softmax(1)[:, 1]
        t_head = (y == 1).float()
        dice = 1 - (2 * (p_head * t_head).sum() + 1) / (p_head.sum() + t_head.sum() + 1)
        loss = ce + 0.5 * dice
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % args.val_every == 0:
            ious = validate()
            history.append({"step": step, "minutes": (time.perf_counter() - t0) / 60,
                            "loss": float(loss.detach()), "val_iou": ious})
            print(f"step {step} {history[-1]['minutes']:.1f} min loss {float(loss):.3f} "
                  f"val IoU bg/head/shaft {ious[0]:.3f}/{ious[1]:.3f}/{ious[2]:.3f}",
                  flush=True)
            if ious[1] > best:
                best = ious[1]
                best_state = {k: v.clone() for k, v in model.state_dict().items()}
    ious = validate()
    if ious[1] > best or best_state is None:
        best, best_state = ious[1], model.state_dict()
    model.load_state_dict(best_state)
    minutes = (time.perf_counter() - t_start) / 60
    meta = {"datasets": [str(r) for r in roots], "frames_train": int(len(tr)),
            "frames_val": int(len(va)), "val_patient_seed": val_seed,
            "train_patient_seeds": sorted({int(s) for s in seeds[tr]}), "steps": step,
            "batch": args.batch, "crop_wh": list(cwh), "lr": args.lr, "seed": args.seed,
            "threads": args.threads, "minutes": round(minutes, 1), "widths": list(WIDTHS),
            "global_context": not args.no_global_context,
            "best_val_head_iou": round(best, 4), "history": history}
    if crop_meta is not None:
        meta["crop"] = crop_meta
    out = Path(args.out)
    export_onnx(model, out, wh, meta)
    print(f"wrote {out} and {out.with_suffix('.json')}: best validation head IoU {best:.3f}, "
          f"{step} steps, {minutes:.1f} min")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    add_arguments(ap)
    raise SystemExit(run(ap.parse_args()))
