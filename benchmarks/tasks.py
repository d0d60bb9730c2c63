"""Every task in ManiSkill's own registry, one short ppo.py run each on this machine: does it train and evaluate?

    python benchmarks/tasks.py                          # all of them (about 40 minutes on 2 cores)
    python benchmarks/tasks.py PushT-v1 PickCube-v1     # some
    python benchmarks/tasks.py --markdown docs/tasks.md # and write the table there

Each task gets ppo.py's defaults but for the sizes of one short iteration (2 envs in 2 CPU env workers, 20 steps
each, 2 eval envs, an evaluation before and after it, no video), in a temporary directory, with no terminal on its
standard input. A row: the task, its observation and action sizes (from the run's checkpoint), its max episode steps,
the result and the seconds the run took. "trains and evaluates" means the run exited 0 and at least one evaluation
episode finished with finite metrics; "missing assets" names the asset ids of the task and its robots that are not
downloaded, as ppo.py finds them (ppo.missing_assets; the run is not started: with no terminal ppo.py would refuse in
one line); "error" gives the run's last line.
"""

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import ppo  # noqa: E402

RUN = (
    "--sim-backend cpu --num-envs 2 --env-workers 2 --num-steps 20 --total-timesteps 40 --num-minibatches 2 "
    "--num-eval-envs 2 --eval-freq 1 --no-capture-video --exp-name t"
).split()


def run_task(env_id: str, timeout: float) -> dict:
    import torch

    with tempfile.TemporaryDirectory() as cwd:
        start = time.time()
        try:
            proc = subprocess.run(
                [sys.executable, str(ROOT / "ppo.py"), "--env-id", env_id, *RUN],
                cwd=cwd,
                stdin=subprocess.DEVNULL,
                capture_output=True,
                text=True,
                timeout=timeout,
            )
            rc, out = proc.returncode, proc.stdout + proc.stderr
        except subprocess.TimeoutExpired:
            rc, out = None, f"no exit within {timeout:g} s"
        seconds = time.time() - start
        ckpt_path = Path(cwd) / "runs" / "t" / "final_ckpt.pt"
        ckpt = torch.load(ckpt_path, weights_only=True) if ckpt_path.is_file() else {}
        evals = eval_returns(Path(cwd) / "runs" / "t") if rc == 0 else []
    lines = [line for line in out.strip().splitlines() if line.strip()]
    if rc == 0 and evals and all(math.isfinite(v) for v in evals):
        result = "trains and evaluates"
    elif rc == 0:
        result = "trains; no eval episode finished"
    else:
        result = f"error: {(lines or ['(no output)'])[-1].removeprefix('error: ')[:150]}"
    return dict(obs=ckpt.get("obs_shape"), act=ckpt.get("act_shape"), result=result, seconds=seconds)


def eval_returns(run_dir: Path) -> list[float]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return [e.value for e in acc.Scalars("eval/return")] if "eval/return" in acc.Tags()["scalars"] else []


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tasks", nargs="*", help="task ids (default: every task in ManiSkill's registry)")
    parser.add_argument("--timeout", type=float, default=900, help="seconds a task's run may take")
    parser.add_argument("--markdown", type=Path, help="also write the table to this file")
    opts = parser.parse_args()
    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
    import mani_skill.envs  # noqa: F401  (registers the tasks)
    from mani_skill.utils.registration import REGISTERED_ENVS

    unknown = [t for t in opts.tasks if t not in REGISTERED_ENVS]
    if unknown:
        parser.exit(1, f"error: not in ManiSkill's registry: {', '.join(unknown)}\n")
    rows = ["| task | obs | act | horizon | result | s |", "|---|---|---|---|---|---|"]
    print("\n".join(rows), flush=True)
    for env_id in opts.tasks or list(REGISTERED_ENVS):
        spec = REGISTERED_ENVS[env_id]
        missing = ppo.missing_assets(env_id)  # what ppo.py refuses to start without, at no terminal
        if missing:
            row = dict(obs=None, act=None, result=f"missing assets: {', '.join(missing)}", seconds=0.0)
        else:
            row = run_task(env_id, opts.timeout)
        dims = [str(row[k][0]) if row[k] else "-" for k in ("obs", "act")]
        rows.append(
            f"| {env_id} | {dims[0]} | {dims[1]} | {spec.max_episode_steps} | {row['result']} | {row['seconds']:.0f} |"
        )
        print(rows[-1], flush=True)
    if opts.markdown:
        opts.markdown.write_text("\n".join(rows) + "\n")


if __name__ == "__main__":
    main()
