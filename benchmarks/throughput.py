"""Raw simulator throughput against ppo.py's training throughput, for the same task, envs and wrappers.

Raw: random actions through the training envs exactly as ppo.py builds them (same backend, num_envs, wrappers and
reconfiguration). Training: ppo.py itself (rollout + update + the periodic evaluation; start-up excluded), read from
the charts/SPS it logs.

    python benchmarks/throughput.py --env-id PushCube-v1 [--raw-steps 4000] [--train-steps 40000] [-- ppo.py flags]
"""

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import ppo  # noqa: E402
sys.path.insert(0, str(ROOT / "benchmarks"))
from summarize import load_scalars  # noqa: E402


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


def train_sps(env_id: str, ppo_flags: list[str], steps: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, str(ROOT / "ppo.py"), "--env-id", env_id, "--total-timesteps", str(steps),
               "--no-capture-video", "--no-save-model", *ppo_flags]
        subprocess.run(cmd, cwd=tmp, check=True, stdout=subprocess.DEVNULL)
        (run,) = (Path(tmp) / "runs").iterdir()
        return load_scalars(run)["charts/SPS"][-1].value


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="PushCube-v1")
    parser.add_argument("--raw-steps", type=int, default=4000, help="env steps (all envs) for the raw measurement")
    parser.add_argument("--train-steps", type=int, default=40000, help="--total-timesteps of the training measurement")
    parser.add_argument("ppo_flags", nargs="*", help="extra ppo.py flags for both measurements (after --)")
    args = parser.parse_args()
    raw, num_envs = raw_sps(args.env_id, args.ppo_flags, args.raw_steps)
    train = train_sps(args.env_id, args.ppo_flags, args.train_steps)
    print(f"{args.env_id}, {num_envs} envs: raw simulator {raw:.0f} SPS, ppo.py training {train:.0f} SPS, "
          f"ratio {train / raw:.2f}")


if __name__ == "__main__":
    main()
