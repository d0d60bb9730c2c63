"""Compares the TensorBoard scalars of two run directories, step by step: the check that a change left training as it
was. The clock's tags (charts/SPS and time/*) differ from run to run, so they are left out.

    python benchmarks/compare_runs.py runs/before runs/after

Prints one line per tag both runs have (identical, or where they first differ) and the tags only one has; exits 1 when
a shared tag differs or a tag is missing from the second run.
"""

import argparse
import sys
from pathlib import Path

CLOCK_TAGS = ("charts/SPS", "time/")


def read_scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """{tag: [(step, value), ...]} in logging order, from a run directory's event files."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    if not list(run_dir.glob("events.out.tfevents.*")):
        sys.exit(f"error: no TensorBoard event file in {run_dir}")
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def compare(a: dict, b: dict) -> tuple[list[str], bool]:
    """Report lines, and whether the runs agree on every tag of the first that is not the clock's."""
    lines, same = [], True
    for tag in sorted(set(a) | set(b)):
        if tag.startswith(CLOCK_TAGS):
            continue
        if tag not in b or tag not in a:
            lines.append(f"{tag}: only in the {'first' if tag in a else 'second'} run")
            same = same and tag in b  # a tag the second run adds is new, not a change
            continue
        if a[tag] == b[tag]:
            lines.append(f"{tag}: identical, {len(a[tag])} values")
            continue
        same = False
        diff = next(
            (i for i, (x, y) in enumerate(zip(a[tag], b[tag], strict=False)) if x != y), min(len(a[tag]), len(b[tag]))
        )
        first = a[tag][diff] if diff < len(a[tag]) else "nothing"
        second = b[tag][diff] if diff < len(b[tag]) else "nothing"
        lines.append(f"{tag}: DIFFERS at value {diff}: (step, value) {first} against {second}")
    return lines, same


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("first", type=Path)
    parser.add_argument("second", type=Path)
    opts = parser.parse_args(argv)
    lines, same = compare(read_scalars(opts.first), read_scalars(opts.second))
    print("\n".join(lines))
    print(f"{'same' if same else 'different'}: every scalar but the clock's (charts/SPS, time/*), step by step")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
