"""Summarise ppo.py runs from their TensorBoard logs: SPS, and steps and wall time until eval success_once first
reaches a threshold, and how well it holds afterwards.

    python benchmarks/summarize.py runs/PushCube-v1__*  [--threshold 0.9]
"""

import argparse
import math
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def load_scalars(run_dir: Path) -> dict:
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: acc.Scalars(tag) for tag in acc.Tags()["scalars"]}


def summarize(run_dir: Path, threshold: float) -> dict:
    scalars = load_scalars(run_dir)
    evals = scalars.get("eval/success_once", [])
    sps = scalars.get("charts/SPS", [])
    start = min(e.wall_time for series in scalars.values() for e in series) if scalars else math.nan
    hit = next((i for i, e in enumerate(evals) if e.value >= threshold), None)
    after = [e.value for e in evals[hit + 1:]] if hit is not None else []
    return dict(
        run=run_dir.name,
        steps=sps[-1].step if sps else 0,
        sps=sps[-1].value if sps else math.nan,
        evals=len(evals),
        final_success=evals[-1].value if evals else math.nan,
        steps_to_threshold=evals[hit].step if hit is not None else None,
        minutes_to_threshold=(evals[hit].wall_time - start) / 60 if hit is not None else None,
        mean_after=sum(after) / len(after) if after else math.nan,
    )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (runs/<run_name>)")
    parser.add_argument("--threshold", type=float, default=0.9, help="eval success_once to reach")
    args = parser.parse_args()
    print(f"{'run':60s} {'steps':>9s} {'SPS':>6s} {'final':>5s} {'steps@thr':>9s} {'min@thr':>7s} {'mean after':>10s}")
    for run in args.runs:
        s = summarize(run, args.threshold)
        hit = s["steps_to_threshold"] is not None
        print(f"{s['run']:60s} {s['steps']:9d} {s['sps']:6.0f} {s['final_success']:5.2f} "
              f"{s['steps_to_threshold'] if hit else '-':>9} {s['minutes_to_threshold'] if hit else math.nan:7.1f} "
              f"{s['mean_after']:10.2f}")


if __name__ == "__main__":
    main()
