"""Resident memory of ppo.py's trainer and its env workers over a run, from the first evaluation to the end.

    python benchmarks/memory.py --env-id StackCube-v1 [--minutes 20] [--every 10] [--csv out.csv] [-- ppo.py flags]

Starts `ppo.py --env-id ENV` (plus the flags after --), samples the RSS of the trainer and of each CPU env worker
(the training envs' workers, then the eval envs'; multiprocessing's fork server and resource tracker are left out)
every `--every` seconds, and stops the run with SIGINT after `--minutes`, as a user's Ctrl-C would. Printed: each
process's RSS at the first evaluation (the first `iter` line ppo.py prints, which comes after iteration 1's
evaluation) and at the last sample before the stop, and the growth between them.
"""

import argparse
import csv
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found += [int(c) for c in (task / "children").read_text().split()]
        except OSError:  # the thread or process ended while being read
            pass
    return found


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None


def sample(trainer: int) -> dict[str, float]:
    """RSS (MB) by role: the trainer, then each env worker in the order they were started. The workers are forked by
    multiprocessing's fork server, the trainer's child, and so carry its command line: they are its children."""
    workers = sorted(w for helper in children(trainer) for w in children(helper))
    roles = {"trainer": rss_mb(trainer), **{f"worker {i} (pid {pid})": rss_mb(pid) for i, pid in enumerate(workers)}}
    return {role: mb for role, mb in roles.items() if mb is not None}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="StackCube-v1")
    parser.add_argument("--minutes", type=float, default=20.0, help="SIGINT the run after this many minutes")
    parser.add_argument("--every", type=float, default=10.0, help="seconds between samples")
    parser.add_argument("--csv", type=Path, help="also write every sample here (time_s, role, rss_mb)")
    parser.add_argument("ppo_flags", nargs="*", help="extra ppo.py flags (after --)")
    opts = parser.parse_args()

    command = [sys.executable, str(ROOT / "ppo.py"), "--env-id", opts.env_id, *opts.ppo_flags]
    run = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    evaluated = threading.Event()

    def watch():  # drains ppo.py's output; its first `iter` line follows the first evaluation
        for line in run.stdout:
            if line.startswith("iter ") and not evaluated.is_set():
                print(f"first evaluation done: {line.strip()}", flush=True)
                evaluated.set()

    threading.Thread(target=watch, daemon=True).start()
    start, rows, first, last = time.monotonic(), [], None, None
    while run.poll() is None and time.monotonic() - start < opts.minutes * 60:
        if evaluated.is_set():
            last = sample(run.pid)
            first = first or last
            rows += [(round(time.monotonic() - start, 1), role, round(mb, 1)) for role, mb in last.items()]
        time.sleep(opts.every if evaluated.is_set() else 1)
    run.send_signal(signal.SIGINT)
    run.wait()
    if first is None or last is None:
        sys.exit(f"error: the run ended (exit {run.returncode}) before its first evaluation")
    if opts.csv:
        with open(opts.csv, "w", newline="") as f:
            csv.writer(f).writerows([("time_s", "role", "rss_mb"), *rows])
    print(f"{opts.env_id}: RSS from the first evaluation to {rows[-1][0] / 60:.1f} min (MB)")
    for role in last:
        if role in first:
            print(f"  {role:24} {first[role]:8.1f} -> {last[role]:8.1f}  ({last[role] - first[role]:+.1f})")
    workers = [r for r in last if r in first and r != "trainer"]
    print(
        f"  {'workers, all':24} {sum(first[r] for r in workers):8.1f} -> {sum(last[r] for r in workers):8.1f}  "
        f"({sum(last[r] - first[r] for r in workers):+.1f})"
    )


if __name__ == "__main__":
    main()
