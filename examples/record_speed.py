"""Time `record` with one and with two local worker processes on the same episodes.

    python examples/record_speed.py --episodes 4 --out /tmp/record_speed

Records `sweep_shaft_visible` at 480x270 for 2 s per episode (50 frames of RGB, masks,
depth, B-mode and labels) into OUT/w1 and OUT/w2 and prints JSON: seconds and frames/s
per worker count and the speed-up.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from pathlib import Path

from scenarios.record import record
from scenarios.scenario import load_scenario


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--out", default="out/record_speed")
    args = p.parse_args(argv)
    sc = load_scenario("sweep_shaft_visible")
    sc = dataclasses.replace(sc, scene=dataclasses.replace(sc.scene, image_scale=0.25),
                             record=dataclasses.replace(sc.record, duration=2.0))
    frames = args.episodes * sc.record.n_frames
    out: dict[str, float | int | str] = {"episodes": args.episodes,
                                         "frames_per_episode": sc.record.n_frames,
                                         "image": "480x270"}
    for w in (1, 2):
        d = Path(args.out) / f"w{w}"
        shutil.rmtree(d, ignore_errors=True)
        t = time.perf_counter()
        record(sc, args.episodes, d, progress=False, workers=w)
        dt = time.perf_counter() - t
        out[f"workers_{w}_s"] = round(dt, 1)
        out[f"workers_{w}_frames_per_s"] = round(frames / dt, 1)
    out["speedup"] = round(float(out["workers_1_s"]) / float(out["workers_2_s"]), 2)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":  # spawned workers import this module: keep the guard
    raise SystemExit(main())
