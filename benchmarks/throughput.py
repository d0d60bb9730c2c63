"""Raw simulator throughput against ppo.py's training throughput, for the same task, envs and wrappers.

Raw: random actions through the training envs exactly as ppo.py builds them (same backend, num_envs, wrappers and
reconfiguration), stepped with all CPU workers together (envs.step: what gymnasium's AsyncVectorEnv does, and the
figure the ratio divides by) and, in alternating chunks of the same run, each worker as soon as its own step is back
(how ppo.py's rollout steps them: the ceiling for the trainer). Training: ppo.py itself (rollout + update + the
periodic evaluation; start-up excluded), read from the charts/SPS it logs. The default 80,000 training steps (50
iterations of the CPU preset) evaluate 3 times, near the share of evaluation in a full run.

    python benchmarks/throughput.py --env-id PushCube-v1 [--repeats 2] [--raw-steps 16000] [--train-steps 80000] [-- ppo.py flags]

A shared machine's speed drifts by ±20-40% over minutes, so each training run is bracketed by raw measurements (raw,
train, raw, train, ..., raw) and every ratio divides by the mean of the raw figures on either side of it. Printed per
run: the ratio (training SPS / raw SPS with the workers stepped together), the trainer's efficiency (training SPS / raw
SPS with each worker stepped on its own: 1.0 for a trainer that costs nothing beyond the simulation), and the
training time split, from the times ppo.py logs, into the rollout (and within it the time spent waiting for the envs),
the update, and the rest (evaluation, logging)."""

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


def raw_sps(env_id: str, ppo_flags: list[str], steps: int) -> tuple[float, float, int]:
    """Random actions through the training envs, stepped two ways in alternating chunks (so that drift cancels): all
    workers together (envs.step, as gymnasium's AsyncVectorEnv steps them) and each worker as soon as its own step is
    back (as ppo.py's rollout steps them). Returns both SPS and num_envs."""
    import tyro

    args = tyro.cli(ppo.Args, args=["--env-id", env_id, *ppo_flags])
    args, backend = ppo.resolve_args(args, torch.cuda.is_available())
    if backend == "cpu":
        torch.set_num_threads(1)
    envs = ppo.make_envs(args, backend, args.num_envs, for_eval=False)
    low, high = ppo.action_bounds(envs, "cpu" if backend == "cpu" else "cuda")
    envs.reset(seed=args.seed)
    act = lambda n: low + (high - low) * torch.rand((n,) + low.shape, device=low.device)  # noqa: E731
    for _ in range(20):  # warm-up
        envs.step(act(args.num_envs))
    chunk, chunks = 100, max(1, steps // args.num_envs // 200)
    together = per_worker = 0.0
    for _ in range(chunks):
        start = time.perf_counter()
        for _ in range(chunk):
            envs.step(act(args.num_envs))
        together += time.perf_counter() - start
        start = time.perf_counter()
        for i, group in enumerate(envs.groups):
            envs.send(i, act(group.stop - group.start))
        for t in range(chunk):
            for i, group in enumerate(envs.groups):
                envs.recv(i)
                if t + 1 < chunk:
                    envs.send(i, act(group.stop - group.start))
        per_worker += time.perf_counter() - start
    envs.close()
    n = chunks * chunk * args.num_envs
    return n / together, n / per_worker, args.num_envs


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
        rollout, wait, update = (sum(e.value for e in scalars[f"time/{k}_time"]) for k in ("rollout", "env_wait", "update"))
        return sps.value, dict(wait=wait / total, inference=(rollout - wait) / total, update=update / total,
                               other=1 - (rollout + update) / total)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="PushCube-v1")
    parser.add_argument("--raw-steps", type=int, default=16000, help="env steps (all envs, both ways) per raw measurement")
    parser.add_argument("--train-steps", type=int, default=80000, help="--total-timesteps of each training run")
    parser.add_argument("--repeats", type=int, default=2, help="training runs, each bracketed by raw measurements")
    parser.add_argument("ppo_flags", nargs="*", help="extra ppo.py flags for both measurements (after --)")
    args = parser.parse_args()
    raw, raw_pipelined, num_envs = raw_sps(args.env_id, args.ppo_flags, args.raw_steps)
    ratios, efficiencies = [], []
    for _ in range(args.repeats):
        train, shares = train_sps(args.env_id, args.ppo_flags, args.train_steps)
        raw_after, raw_pipelined_after, _ = raw_sps(args.env_id, args.ppo_flags, args.raw_steps)
        ratios.append(train / ((raw + raw_after) / 2))
        efficiencies.append(train / ((raw_pipelined + raw_pipelined_after) / 2))
        print(f"{args.env_id}, {num_envs} envs: raw simulator {raw:.0f} then {raw_after:.0f} SPS with all workers stepped "
              f"together ({raw_pipelined:.0f} then {raw_pipelined_after:.0f} with each stepped on its own), ppo.py "
              f"training {train:.0f} SPS: ratio {ratios[-1]:.2f}, trainer efficiency {efficiencies[-1]:.2f}. Training "
              f"time: rollout {shares['wait'] + shares['inference']:.0%} (waiting for the envs {shares['wait']:.0%}), "
              f"update {shares['update']:.0%}, evaluation and the rest {shares['other']:.0%}", flush=True)
        raw, raw_pipelined = raw_after, raw_pipelined_after
    print(f"{args.env_id}: ratio {statistics.median(ratios):.2f} (median of {len(ratios)}: "
          f"{', '.join(f'{r:.2f}' for r in ratios)}), trainer efficiency {statistics.median(efficiencies):.2f}")


if __name__ == "__main__":
    main()
