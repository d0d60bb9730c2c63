"""The cost of torchrun data parallelism on one CPU machine: the same training, 1 process of N envs (its CPU env
workers on every core) against K torchrun ranks of N/K envs each (the cores split between the ranks), in turns.

    python benchmarks/ddp_overhead.py [--env-id PushCube-v1] [--ranks 2] [--num-envs 16] [--iterations 16] [--rounds 3]

Each run is a real ppo.py run (evaluation at iteration 1 and at the end, no checkpoints) in a scratch directory; its
training SPS is the last iteration line's (env steps of every rank per second since training began). Printed: each
pair and the ratio of the K-rank SPS to the 1-process SPS.
"""

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

PPO = Path(__file__).resolve().parent.parent / "ppo.py"
SPS = re.compile(r"^iter \d+/\d+ \| step \d+ \| SPS (\d+)", re.M)


def training_sps(launcher: list, flags: list) -> int:
    with tempfile.TemporaryDirectory() as cwd:
        result = subprocess.run([*launcher, str(PPO), *flags], cwd=cwd, capture_output=True, text=True)
    found = SPS.findall(result.stdout)
    if result.returncode != 0 or not found:
        sys.exit(f"error: {' '.join(launcher)} ppo.py failed (rc {result.returncode}):\n{result.stderr[-2000:]}")
    return int(found[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="PushCube-v1")
    parser.add_argument("--ranks", type=int, default=2)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--iterations", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=3)
    opts = parser.parse_args()
    steps = 100  # the CPU preset's --num-steps
    flags = [
        "--env-id",
        opts.env_id,
        "--sim-backend",
        "cpu",
        "--num-envs",
        str(opts.num_envs),
        "--total-timesteps",
        str(opts.iterations * opts.num_envs * steps),
        "--eval-freq",
        str(opts.iterations),
        "--no-save-model",
    ]
    one = [sys.executable]
    ranks = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(opts.ranks)]
    ratios = []
    for round_ in range(1, opts.rounds + 1):
        first, second = training_sps(one, flags), training_sps(ranks, flags)
        ratios.append(second / first)
        print(
            f"round {round_}: 1 process x {opts.num_envs} envs {first} SPS, {opts.ranks} ranks x "
            f"{opts.num_envs // opts.ranks} envs {second} SPS, ratio {ratios[-1]:.2f}",
            flush=True,
        )
    print(
        f"{opts.env_id}: {opts.ranks} ranks / 1 process, training SPS ratio: median {statistics.median(ratios):.2f}, "
        f"range {min(ratios):.2f}-{max(ratios):.2f} over {opts.rounds} rounds"
    )


if __name__ == "__main__":
    main()
