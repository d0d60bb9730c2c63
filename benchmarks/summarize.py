"""Summarise ppo.py runs from their TensorBoard logs: SPS, and steps and wall time until eval success_once first
reaches a threshold, how well it holds afterwards, and eval success_at_end beside it.

    python benchmarks/summarize.py runs/PushCube-v1__*  [--threshold 0.9] [--until-minutes 30]
    python benchmarks/summarize.py runs/MS-CartpoleBalance-v1__* --metric return --threshold 900  # no success test
"""

import argparse
import math
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def load_scalars(run_dir: Path) -> dict:
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: acc.Scalars(tag) for tag in acc.Tags()["scalars"]}


def mean(values: list) -> float:
    return sum(values) / len(values) if values else math.nan


def summarize(run_dir: Path, threshold: float, until_minutes: float = math.inf, metric: str = "success_once") -> dict:
    """The first evaluation whose eval/`metric` reaches `threshold`, and the evaluations after it that come within
    `until_minutes` of the run's first logged step."""
    scalars = load_scalars(run_dir)
    start = min(e.wall_time for series in scalars.values() for e in series) if scalars else math.nan

    def within_time(tag: str) -> list:
        return [e for e in scalars.get(tag, []) if (e.wall_time - start) / 60 <= until_minutes]

    evals, sps = within_time(f"eval/{metric}"), within_time("charts/SPS")
    at_end = {e.step: e.value for e in scalars.get("eval/success_at_end", [])}
    hit = next((i for i, e in enumerate(evals) if e.value >= threshold), None)
    after = evals[hit + 1 :] if hit is not None else []
    return dict(
        run=run_dir.name,
        steps=sps[-1].step if sps else 0,
        sps=sps[-1].value if sps else math.nan,
        evals=len(evals),
        final_success=evals[-1].value if evals else math.nan,
        steps_to_threshold=evals[hit].step if hit is not None else None,
        minutes_to_threshold=(evals[hit].wall_time - start) / 60 if hit is not None else None,
        at_end_at_threshold=at_end.get(evals[hit].step, math.nan) if hit is not None else math.nan,
        evals_after=[e.value for e in after],
        mean_after=mean([e.value for e in after]),
        at_end_after=mean([at_end[e.step] for e in after if e.step in at_end]),
    )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (runs/<run_name>)")
    parser.add_argument("--threshold", type=float, default=0.9, help="the eval metric's value to reach")
    parser.add_argument(
        "--metric",
        default="success_once",
        help="the eval metric (eval/METRIC): success_once, or return for a task with no success test",
    )
    parser.add_argument(
        "--until-minutes",
        type=float,
        default=math.inf,
        help="ignore what the runs logged after this many minutes of wall time",
    )
    args = parser.parse_args()
    missing = [str(run) for run in args.runs if not run.is_dir()]
    if missing:  # TensorBoard's reader would end in a traceback
        parser.exit(1, f"error: no run directory {', '.join(missing)}; pass runs/<run_name> folders of ppo.py runs\n")
    print(
        f"{'run':44s} {'steps':>9s} {'SPS':>6s} {'final':>5s} {'steps@thr':>9s} {'min@thr':>7s} {'end@thr':>7s} "
        f"{'mean after':>10s} {'end after':>9s}"
    )
    for run in args.runs:
        s = summarize(run, args.threshold, args.until_minutes, args.metric)
        hit = s["steps_to_threshold"] is not None
        print(
            f"{s['run']:44s} {s['steps']:9d} {s['sps']:6.0f} {s['final_success']:5.2f} "
            f"{s['steps_to_threshold'] if hit else '-':>9} {s['minutes_to_threshold'] if hit else math.nan:7.1f} "
            f"{s['at_end_at_threshold']:7.2f} {s['mean_after']:10.2f} {s['at_end_after']:9.2f}"
        )
        if s["evals_after"]:
            print(f"    evals after: {', '.join(f'{v:.2f}' for v in s['evals_after'])}")


if __name__ == "__main__":
    main()
