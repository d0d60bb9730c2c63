"""The simulator's limit against ppo.py's training speed, for the same task, envs and wrappers.

    python benchmarks/throughput.py --env-id PushCube-v1 [--obs-mode rgb] [--rounds 5] [--iterations 2]
        [--raw-steps 400] [-- ppo.py flags]

This machine's speed drifts by 20-40% within minutes, more than the effects measured, so the figures are taken in
turns, in one process, over envs made alike (ppo.py's own makers, at the preset or the ppo.py flags given): each round
measures

- raw, the simulator's limit (from pixels, its cameras rendering): the CPU envs stepped with random actions in a
  plain loop, one process per core, each with its share of the envs, one torch thread, under torch.inference_mode as
  ppo.py's env workers step them (on GPU, the envs in this process under inference_mode); half its steps before the
  training iterations and half after, so that a drift during the round weighs on both;
- training: `--iterations` calls of ppo.train_iteration, the function train() calls for each iteration, on a learner
  from ppo.make_learner. Its rollout SPS is the batch over the rollout's time (rollout and GAE), its update the
  seconds of the PPO update. The evaluation train() runs every --eval-freq iterations is timed once and its share,
  a --eval-freq-th of it per iteration, is added to the training time; start-up, TensorBoard and checkpoints are not.

Printed per round and as the median (min-max) over the rounds: raw SPS, rollout SPS, update seconds per iteration,
training SPS, and the ratios of rollout and training SPS to raw SPS of the same round.
"""

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import ppo  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="PushCube-v1")
    parser.add_argument("--obs-mode", default="state", help="ppo.py's --obs-mode: state, rgb, rgbd or depth")
    parser.add_argument("--rounds", type=int, default=5, help="rounds of raw steps then training iterations")
    parser.add_argument("--iterations", type=int, default=2, help="training iterations per round")
    parser.add_argument(
        "--raw-steps", type=int, default=400, help="raw steps per env per round, half before its iterations, half after"
    )
    parser.add_argument("ppo_flags", nargs="*", help="extra ppo.py flags (after --)")
    opts = parser.parse_args()

    import tyro

    argv = ["--env-id", opts.env_id, "--obs-mode", opts.obs_mode, *opts.ppo_flags]
    args, backend = ppo.resolve_args(tyro.cli(ppo.Args, args=argv), torch.cuda.is_available(), ppo.flags_given(argv))
    ppo.check_task(args)  # as main() does: whole episodes unless --num-eval-steps is given
    device = torch.device("cuda" if backend == "gpu" else "cpu")
    ppo.seed_everything(args, backend)
    envs = ppo.make_envs(args, backend, args.num_envs, device, for_eval=False)
    eval_envs = ppo.make_envs(args, backend, args.num_eval_envs, device, for_eval=True)
    raw = RawCPUEnvs(args) if backend == "cpu" else RawLocalEnvs(envs)
    try:
        rounds = measure(opts, args, backend, device, envs, eval_envs, raw)
    finally:
        raw.close()
        envs.close()
        eval_envs.close()
    report(opts, args, rounds)


def measure(opts, args, backend: str, device, envs, eval_envs, raw) -> list[dict]:
    learner = ppo.make_learner(args, envs, None, device)
    update_threads = ppo.RANKS.cores() if backend == "cpu" else torch.get_num_threads()
    start = time.perf_counter()
    eval_envs.evaluate(learner.agent, args.num_eval_steps, seed=args.seed)
    eval_share = (time.perf_counter() - start) / args.eval_freq  # per iteration
    raw.steps(min(opts.raw_steps, 10))  # warm-up: the first steps of a new env are slower
    ppo.train_iteration(learner, envs, args, update_threads)
    rounds = []
    for _ in range(opts.rounds):
        before = raw.steps(opts.raw_steps // 2)
        rollout = update = 0.0
        for _ in range(opts.iterations):
            result = ppo.train_iteration(learner, envs, args, update_threads)
            learner.iteration, learner.global_step = learner.iteration + 1, learner.global_step + args.batch_size
            rollout, update = rollout + result.rollout_time, update + result.update_time
        raw_sps = 2 / (1 / before + 1 / raw.steps(opts.raw_steps // 2))  # the two halves' steps over their time
        batch = opts.iterations * args.batch_size
        training_sps = batch / (rollout + update + opts.iterations * eval_share)
        rounds.append(
            dict(raw=raw_sps, rollout=batch / rollout, update=update / opts.iterations, training=training_sps)
        )
        print(line(rounds[-1]), flush=True)
    return rounds


def line(r: dict) -> str:
    return (
        f"raw {r['raw']:.0f} SPS | rollout {r['rollout']:.0f} SPS ({r['rollout'] / r['raw']:.2f}x raw) | update "
        f"{r['update']:.2f} s/iteration | training {r['training']:.0f} SPS ({r['training'] / r['raw']:.2f}x raw)"
    )


def report(opts, args, rounds: list[dict]):
    def spread(values, digits=2):
        return f"{statistics.median(values):.{digits}f} ({min(values):.{digits}f}-{max(values):.{digits}f})"

    print(
        f"{args.env_id}, {args.num_envs} envs, {args.num_steps} steps a rollout, {opts.rounds} rounds: median (min-max)"
    )
    for key, unit in [("raw", "SPS"), ("rollout", "SPS"), ("update", "s/iteration"), ("training", "SPS")]:
        print(f"  {key:9s}{spread([r[key] for r in rounds], 2 if key == 'update' else 0)} {unit}")
    for key in ("rollout", "training"):
        print(f"  {key} / raw: {spread([r[key] / r['raw'] for r in rounds])}")


def raw_worker(pipe, env_fns: list, seed: int):
    """Steps its envs with random actions, when told how many steps, and answers with the seconds it took."""
    torch.set_num_threads(1)
    os.environ.setdefault("LP_NUM_THREADS", "1")  # as ppo.py's env_worker
    with torch.inference_mode():
        envs = [make() for make in env_fns]
        for i, env in enumerate(envs):
            env.reset(seed=seed + i)
            env.action_space.seed(seed + i)
        pipe.send(None)
        while (steps := pipe.recv()) is not None:
            start = time.perf_counter()
            for _ in range(steps):
                for env in envs:
                    _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                    if terminated or truncated:
                        env.reset()
            pipe.send(time.perf_counter() - start)
        for env in envs:
            env.close()


class RawCPUEnvs:
    """ppo.py's CPU envs in one plain-loop process per core, as many envs each as ppo.py's workers hold."""

    def __init__(self, args):
        self.num_envs = args.num_envs
        workers = ppo.env_worker_count(args.num_envs, args.env_workers or ppo.RANKS.cores())
        env_fns, share = ppo.cpu_env_fns(args, args.num_envs, for_eval=False), args.num_envs // workers
        context = mp.get_context("forkserver")
        self.pipes, self.processes = [], []
        for w in range(workers):
            pipe, child = context.Pipe()
            worker_fns = env_fns[w * share : (w + 1) * share]
            process = context.Process(target=raw_worker, args=(child, worker_fns, args.seed + w * share), daemon=True)
            process.start()
            self.pipes.append(pipe)
            self.processes.append(process)
        for pipe in self.pipes:
            pipe.recv()

    def steps(self, steps: int) -> float:
        """SPS over all the envs: steps per env each, all processes at once."""
        for pipe in self.pipes:
            pipe.send(steps)
        return steps * self.num_envs / max(pipe.recv() for pipe in self.pipes)

    def close(self):
        for pipe in self.pipes:
            pipe.send(None)
        for process in self.processes:
            process.join()


class RawLocalEnvs:
    """The envs of this process (GPU simulation): random actions through ManiSkillVectorEnv, under inference_mode."""

    def __init__(self, envs):
        self.envs = envs.envs
        self.low, self.high = ppo.action_bounds(envs, envs.device)

    def steps(self, steps: int) -> float:
        with torch.inference_mode():
            start = time.perf_counter()
            for _ in range(steps):
                noise = torch.rand((self.envs.num_envs, *self.low.shape), device=self.low.device)
                self.envs.step(self.low + (self.high - self.low) * noise)
            if self.low.is_cuda:
                torch.cuda.synchronize()
            return steps * self.envs.num_envs / (time.perf_counter() - start)

    def close(self):
        """The envs are ppo.py's training envs, closed with them."""


if __name__ == "__main__":
    main()
