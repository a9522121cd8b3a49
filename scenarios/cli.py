"""The `lustwin` command line: demo, bench, view, study."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path


def _cmd_demo(args: argparse.Namespace) -> int:
    from scenarios.demo import run_demo

    report = run_demo(Path(args.out), quick=args.quick, seed=args.seed)
    print(f"demo written to {report.parent}: {report.name}, demo.mp4, errors.png")
    return 0


# `lustwin bench NAME` and `lustwin study NAME`: NAME -> (module, function). The function
# takes `quick` (and, for studies, `out` and `seed`) and returns a JSON-able dict.
BENCHES = {
    "sim": ("scenarios.bench.sim", "bench_sim"),
    "lup": ("scenarios.bench.lup", "bench_lup"),
    "us": ("scenarios.bench.us", "bench_us"),
    "env": ("scenarios.bench.env", "bench_env"),
    "tracking": ("scenarios.bench.tracking", "bench_tracking"),
    "seg": ("scenarios.bench.seg", "bench_seg"),
    "registration": ("scenarios.bench.registration", "bench_registration"),
}
STUDIES = {
    "lup": ("scenarios.studies.lup", "study_lup"),
    "tracking": ("scenarios.studies.tracking", "study_tracking"),
    "registration": ("scenarios.studies.registration", "study_registration"),
}
# Commands with their own arguments: name -> module with `add_arguments(parser)` and
# `run(args) -> int`. The module must import quickly (heavy imports inside `run`).
COMMANDS: dict[str, str] = {
    "record": "scenarios.record",
    "regress": "scenarios.regress",
    "soak": "scenarios.soak",
    "train-seg": "scenarios.seg.train",
}


def _load(module: str, name: str):
    return getattr(importlib.import_module(module), name)


def _cmd_bench(args: argparse.Namespace) -> int:
    result = _load(*BENCHES[args.target])(quick=args.quick)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k:>40}: {v}")
    return 0


def _cmd_study(args: argparse.Namespace) -> int:
    out = args.out or f"out/study_{args.name}"
    table = _load(*STUDIES[args.name])(Path(out), quick=args.quick, seed=args.seed)
    print(json.dumps(table, indent=2) if args.json else f"study written to {out}")
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from scenarios.viewer import open_viewer

    return open_viewer(seed=args.seed)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lustwin", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run the flagship scenario; write video, plots, report")
    d.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    d.add_argument("--quick", action="store_true", help="a few seconds of simulated surgery")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=_cmd_demo)

    b = sub.add_parser("bench", help="measure speed (prints figures; never asserts)")
    b.add_argument("target", choices=sorted(BENCHES))
    b.add_argument("--json", action="store_true", help="print JSON")
    b.add_argument("--quick", action="store_true", help="fewer repetitions")
    b.set_defaults(func=_cmd_bench)

    s = sub.add_parser("study", help="run an evaluation study")
    s.add_argument("name", choices=sorted(STUDIES))
    s.add_argument("--out", default=None, help="output folder (default: out/study_NAME)")
    s.add_argument("--quick", action="store_true", help="fewer trials")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--json", action="store_true", help="print the table as JSON")
    s.set_defaults(func=_cmd_study)

    v = sub.add_parser("view", help="open the interactive MuJoCo viewer on the scene")
    v.add_argument("--seed", type=int, default=0)
    v.set_defaults(func=_cmd_view)

    for name, module in COMMANDS.items():
        mod = importlib.import_module(module)
        c = sub.add_parser(name, help=(mod.__doc__ or "").strip().splitlines()[0])
        mod.add_arguments(c)
        c.set_defaults(func=mod.run)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
