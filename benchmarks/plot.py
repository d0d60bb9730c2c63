"""Learning curves from ppo.py's TensorBoard logs: eval success_once against env steps and against wall time, one
line per run, on one PNG.

    python benchmarks/plot.py runs/PushCube-v1__* --out docs/pushcube_cpu.png [--title "PushCube-v1, CPU"]
"""

import argparse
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
    args = parser.parse_args()

    fig, (by_step, by_time) = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for run in sorted(args.runs):
        scalars = load_scalars(run)
        if args.tag not in scalars:
            print(f"skipping {run}: no {args.tag}")
            continue
        series = scalars[args.tag]
        start = min(e.wall_time for s in scalars.values() for e in s)
        label = run.name.split("__")[0] + " seed " + run.name.split("__")[2] if run.name.count("__") >= 3 else run.name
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
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
