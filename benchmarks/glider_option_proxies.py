"""Fixed-design proxies of the glider's modelling choices: which design the model prefers under each.

For each option of section 3 of the glider study (the rows of benchmarks/glider_sensitivity.py:
the default, then the default with one GliderParams field changed) and each of two designs
(the paper's low-aspect-ratio optimum and our co-design's high-aspect-ratio one), trains a
fixed-design policy (`coaegis run glider --mode fixed`, the preset but for --total-steps, seed
0) and flies it on the same fresh missions (`coaegis evaluate`'s episode set 0, under the
option it was trained with). Prints a markdown table: the fresh score of each design, mean ±
s.e., and their paired difference (same missions) with its s.e. and the ratio of the two.

A proxy of one seed: it ranks designs by what one policy learned to fly. Shorter than the
preset's 6 M steps it measures nothing (docs/studies/glider.md, the coarse sweep: at 1 M steps no
point has learned to fly, and designs that crash at once score best); 14 runs of 6 M steps
take about 3 h on an idle 2-core machine, so `--only` splits them over sessions. Resumable: a
finished (option, design) run is not run again, and its evaluation is cached beside it.

    .venv/bin/python benchmarks/glider_option_proxies.py --out DIR [--total-steps 6000000] [--workers 2] [--only SLUG]
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from _common import coaegis_command, load_average, machine_note, markdown_table
from glider_sensitivity import OPTIONS  # noqa: E402

from coaegis.services.report.evaluate import cached_reevaluate  # noqa: E402

DESIGNS = {"paper optimum": "s_ref=0.133,aspect_ratio=6.05", "co-design": "s_ref=0.128,aspect_ratio=24.0"}


def slug(option: dict) -> str:
    return "default" if not option else "-".join(f"{k}={v}" for k, v in option.items())


def run_one(run_dir: Path, design: str, option: dict, args: argparse.Namespace) -> float:
    """Train the fixed design unless it is done; seconds spent (0 when it was)."""
    if (run_dir / "summary.json").exists():
        return 0.0
    if (run_dir / "run.json").exists():  # an interrupted run continues from its checkpoints
        cmd = [*coaegis_command(), "run", "--resume", str(run_dir), "--workers", str(args.workers), "--no-progress"]
    else:
        sets = [x for k, v in option.items() for x in ("--set", f"case_params.{k}={_toml(v)}")]
        cmd = [*coaegis_command(), "run", "glider", "--mode", "fixed", "--design", design, "--seed", "0",
               "--total-steps", str(args.total_steps), "--workers", str(args.workers), "--no-progress",
               "--run-dir", str(run_dir), *sets]
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    with open(run_dir.parent / f"{run_dir.name}.log", "ab") as log:
        code = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
    if code != 0:
        sys.exit(f"`{' '.join(cmd)}` failed ({code}); its output: {run_dir.parent / (run_dir.name + '.log')}")
    return time.monotonic() - started


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return f'"{value}"' if isinstance(value, str) else str(value)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="directory of the runs (resumable)")
    p.add_argument("--total-steps", type=int, default=6_000_000,
                   help="steps per run (a multiple of n_env = 128; default the preset's: at 1 M nothing is learned yet)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--episodes", type=int, default=64, help="fresh missions per run")
    p.add_argument("--only", action="append", default=[], metavar="SLUG",
                   help="run only these options (e.g. default, induced_drag=none); repeatable")
    args = p.parse_args()
    load_start = load_average()
    options = [o for o in OPTIONS if not args.only or slug(o) in args.only]
    rows, spent = [], 0.0
    for option in options:
        scores = {}
        for name, design in DESIGNS.items():
            run_dir = args.out / slug(option) / name.replace(" ", "_")
            spent += run_one(run_dir, design, option, args)
            scores[name] = np.array(cached_reevaluate(run_dir, args.out / "evaluations" / slug(option),
                                                      args.episodes)["returns"])
            print(f"{slug(option)} / {name}: {scores[name].mean():,.1f}", file=sys.stderr)
        a, b = scores["co-design"], scores["paper optimum"]
        diff = a - b
        sem = lambda x: x.std(ddof=1) / math.sqrt(len(x))  # noqa: E731
        rows.append([slug(option), f"{b.mean():,.0f} ± {sem(b):,.0f}", f"{a.mean():,.0f} ± {sem(a):,.0f}",
                     f"{diff.mean():+,.0f} ± {sem(diff):,.0f}", f"{diff.mean() / sem(diff):+.1f}"])
    print(f"glider, fixed designs, {args.total_steps:,} steps each (seed 0), {args.episodes} fresh missions "
          f"(episode set 0); training time this call {spent / 60:.1f} min\n")
    print(markdown_table(["option", "paper optimum (0.133, 6.05)", "co-design (0.128, 24)",
                          "co-design − paper (paired)", "in s.e."], rows))
    print("\n" + machine_note(load_start))


if __name__ == "__main__":
    main()
