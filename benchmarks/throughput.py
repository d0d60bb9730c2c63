"""Raw simulator throughput against ppo.py's training throughput, for the same task, envs and wrappers.

Raw: random actions through the training envs exactly as ppo.py builds them (same backend, num_envs, wrappers and
reconfiguration). Training: ppo.py itself (rollout + update + the periodic evaluation; start-up excluded), read from
the charts/SPS it logs.

    python benchmarks/throughput.py --env-id PushCube-v1 [--repeats 2] [--raw-steps 8000] [--train-steps 32000] [-- ppo.py flags]

A shared machine's speed drifts by ±20% over minutes, so each training run is bracketed by raw measurements (raw,
train, raw, train, ..., raw) and every ratio divides by the mean of the raw figures on either side of it. The
training time is also split, from the times ppo.py logs, into simulating (inside envs.step), policy inference and
buffers, update, and the rest (evaluation, logging). Simulating under the policy's actions can be slower than under
random ones: a policy that touches the cube makes contacts for PhysX to solve. So the script also prints the
trainer's efficiency: training SPS over the simulator's SPS under the same run's actions, 1.0 for a trainer that costs
nothing beyond the simulation.
"""

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import ppo  # noqa: E402
from summarize import load_scalars  # noqa: E402  (beside this script, as in plot.py)


def raw_sps(env_id: str, ppo_flags: list[str], steps: int) -> tuple[float, int]:
    import tyro

    args = tyro.cli(ppo.Args, args=["--env-id", env_id, *ppo_flags])
    args, backend = ppo.resolve_args(args, torch.cuda.is_available())
    if backend == "cpu":
        torch.set_num_threads(1)
    envs = ppo.make_envs(args, backend, args.num_envs, for_eval=False)
    low, high = ppo.action_bounds(envs, "cpu" if backend == "cpu" else "cuda")
    envs.reset(seed=args.seed)
    act = lambda: low + (high - low) * torch.rand((args.num_envs,) + low.shape, device=low.device)  # noqa: E731
    for _ in range(20):  # warm-up
        envs.step(act())
    n = max(1, steps // args.num_envs)
    start = time.perf_counter()
    for _ in range(n):
        envs.step(act())
    elapsed = time.perf_counter() - start
    envs.close()
    return n * args.num_envs / elapsed, args.num_envs


def train_sps(env_id: str, ppo_flags: list[str], steps: int) -> tuple[float, dict]:
    """ppo.py's own SPS over the whole run; the shares of its wall time spent simulating (inside envs.step), in policy
    inference and buffers (the rest of the rollout), in the update and in everything else (evaluation, logging); and
    the simulator's SPS under the policy's actions."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, str(ROOT / "ppo.py"), "--env-id", env_id, "--total-timesteps", str(steps),
               "--no-capture-video", "--no-save-model", *ppo_flags]
        subprocess.run(cmd, cwd=tmp, check=True, stdout=subprocess.DEVNULL)
        (run,) = (Path(tmp) / "runs").iterdir()
        scalars = load_scalars(run)
        sps = scalars["charts/SPS"][-1]
        total = sps.step / sps.value
        rollout, sim, update = (sum(e.value for e in scalars[f"time/{k}_time"]) for k in ("rollout", "env_step", "update"))
        return sps.value, dict(sim=sim / total, inference=(rollout - sim) / total, update=update / total,
                               other=1 - (rollout + update) / total, policy_sim_sps=sps.step / sim)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="PushCube-v1")
    parser.add_argument("--raw-steps", type=int, default=8000, help="env steps (all envs) per raw measurement")
    parser.add_argument("--train-steps", type=int, default=32000, help="--total-timesteps of each training run")
    parser.add_argument("--repeats", type=int, default=2, help="training runs, each bracketed by raw measurements")
    parser.add_argument("ppo_flags", nargs="*", help="extra ppo.py flags for both measurements (after --)")
    args = parser.parse_args()
    raw, num_envs = raw_sps(args.env_id, args.ppo_flags, args.raw_steps)
    ratios = []
    for _ in range(args.repeats):
        train, shares = train_sps(args.env_id, args.ppo_flags, args.train_steps)
        raw_after, _ = raw_sps(args.env_id, args.ppo_flags, args.raw_steps)
        ratios.append(train / ((raw + raw_after) / 2))
        print(f"{args.env_id}, {num_envs} envs: raw simulator {raw:.0f} then {raw_after:.0f} SPS, ppo.py training "
              f"{train:.0f} SPS, ratio {ratios[-1]:.2f}. Training time: simulating {shares['sim']:.0%} (at "
              f"{shares['policy_sim_sps']:.0f} SPS under the policy's actions), policy inference and buffers "
              f"{shares['inference']:.0%}, update {shares['update']:.0%}, evaluation and the rest {shares['other']:.0%}; "
              f"trainer efficiency {shares['sim']:.2f}", flush=True)
        raw = raw_after
    print(f"{args.env_id}: ratio {statistics.median(ratios):.2f} (median of {len(ratios)}: "
          f"{', '.join(f'{r:.2f}' for r in ratios)})")


if __name__ == "__main__":
    main()
