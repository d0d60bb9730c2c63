"""Learning curves from ppo.py's TensorBoard logs: eval success_once against env steps and against wall time, one
line per run, on one PNG.

    python benchmarks/plot.py runs/PushCube-v1__* --out docs/pushcube_cpu.png [--title "PushCube-v1, CPU"]
    python benchmarks/plot.py runs/* --grid --until-minutes 20 --out docs/tasks_cpu.png   # a panel per task

--grid draws one panel per task (the run directory's name up to its first "__"), against env steps, with each run's
eval/success_once, or eval/return for a task with no success test.
"""

import argparse
import math
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display needed
import matplotlib.pyplot as plt  # noqa: E402
from summarize import load_scalars  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (runs/<run_name>)")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--tag", default="eval/success_once", help="TensorBoard scalar to plot")
    parser.add_argument("--title", default=None)
    parser.add_argument("--grid", action="store_true", help="one panel per task, against env steps")
    parser.add_argument(
        "--until-minutes",
        type=float,
        default=math.inf,
        help="leave out what the runs logged after this many minutes of wall time",
    )
    args = parser.parse_args()
    if args.grid:
        return grid(args.runs, args.out, args.until_minutes, args.title)

    fig, (by_step, by_time) = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for run in sorted(args.runs):
        scalars = load_scalars(run)
        if args.tag not in scalars:
            print(f"skipping {run}: no {args.tag}")
            continue
        series, start = logged_within(scalars, args.tag, args.until_minutes)
        label = f"{run.name.split('__')[0]} {seed_label(run)}" if seed_label(run) != run.name else run.name
        by_step.plot([e.step for e in series], [e.value for e in series], marker=".", label=label)
        by_time.plot([(e.wall_time - start) / 60 for e in series], [e.value for e in series], marker=".", label=label)
    by_step.set_xlabel("env steps")
    by_time.set_xlabel("wall time (minutes)")
    by_step.set_ylabel(args.tag)
    for ax in (by_step, by_time):
        ax.grid(alpha=0.3)
        ax.set_ylim(-0.05, 1.05)
    by_time.legend(loc="lower right")
    fig.suptitle(args.title or args.tag)
    save(fig, args.out)


def logged_within(scalars: dict, tag: str, until_minutes: float) -> tuple[list, float]:
    """The tag's events within until_minutes of the run's first logged step, and that step's wall time."""
    start = min((e.wall_time for s in scalars.values() for e in s), default=0.0)
    return [e for e in scalars.get(tag, []) if (e.wall_time - start) / 60 <= until_minutes], start


def seed_label(run: Path) -> str:
    """ "seed S" for ppo.py's own run names ({env_id}__ppo__{seed}__{time}), else the name."""
    parts = run.name.split("__")
    return f"seed {parts[2]}" if len(parts) >= 4 else run.name


def grid(runs: list[Path], out: Path, until_minutes: float, title: str | None):
    tasks = defaultdict(list)
    for run in sorted(runs):
        tasks[run.name.split("__")[0]].append(run)
    cols = min(3, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.4 * rows), squeeze=False)
    for ax, (task, task_runs) in zip(axes.flat, tasks.items(), strict=False):
        for run in task_runs:
            scalars = load_scalars(run)
            tag = "eval/success_once" if "eval/success_once" in scalars else "eval/return"
            series, _ = logged_within(scalars, tag, until_minutes)
            ax.plot([e.step for e in series], [e.value for e in series], marker=".", label=seed_label(run))
        ax.set_title(task)
        ax.set_xlabel("env steps")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))  # 1e6-style ticks do not overlap in a panel
        ax.set_ylabel(tag.split("/")[1])
        ax.grid(alpha=0.3)
        if tag == "eval/success_once":
            ax.set_ylim(-0.05, 1.05)
        ax.legend(loc="best", fontsize="small")
    for ax in axes.flat[len(tasks) :]:
        ax.axis("off")
    if title:
        fig.suptitle(title)
    save(fig, out)


def save(fig, out: Path):
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
