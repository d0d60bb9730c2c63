"""Raw simulator throughput against ppo.py's training throughput, for the same task, envs and wrappers.

    python benchmarks/throughput.py --env-id PushCube-v1 [--iterations 50] [--raw-steps 800] [-- ppo.py flags]

This machine's speed drifts by 20-40% within minutes, more than the effects measured, so the two figures are taken
in turns, in one process, over envs made alike (same backend, num_envs, wrappers and reconfiguration as ppo.py builds):

- raw: `--raw-steps` env steps of random actions through envs.raw_step, which on CPU sends every worker its actions
  and waits for all of them at every step, as gymnasium's AsyncVectorEnv does. On CPU these are workers of their own
  whose envs step with torch's autograd bookkeeping on, as a plain gymnasium loop steps them, where ppo.py's workers
  step under torch.inference_mode: the raw figure measures the machine and the simulator, not ppo.py.
- training: one ppo.py iteration built from ppo.py's own functions as train() calls them (envs.rollout, compute_gae,
  ppo_update with every core, and eval_envs.evaluate at iteration 1, every --eval-freq and after the last), so the
  periodic evaluation is included; start-up, TensorBoard writes and checkpoints are not.

and this repeats `--iterations` times (the default 50 evaluates 3 times, near a full run's share). Printed: SPS of
each, their ratio, and where the training time went.
"""

import argparse
import functools
import os
import sys
import time
from collections import Counter
from pathlib import Path

import gymnasium as gym
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import ppo  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="PushCube-v1")
    parser.add_argument("--iterations", type=int, default=50, help="training iterations, each beside raw steps")
    parser.add_argument(
        "--raw-steps", type=int, default=800, help="env steps (all envs) of each raw kind per iteration"
    )
    parser.add_argument("ppo_flags", nargs="*", help="extra ppo.py flags (after --)")
    opts = parser.parse_args()

    import tyro

    argv = ["--env-id", opts.env_id, *opts.ppo_flags]
    args, backend = ppo.resolve_args(tyro.cli(ppo.Args, args=argv), torch.cuda.is_available(), ppo.flags_given(argv))
    ppo.check_task(args)  # as main() does: whole episodes unless --num-eval-steps is given
    device = torch.device("cuda" if backend == "gpu" else "cpu")
    torch.manual_seed(args.seed)  # as main() does: the same policy and noise every time, so the figures repeat
    torch.distributions.Distribution.set_default_validate_args(False)
    if backend == "cpu":
        torch.set_num_threads(1)
    envs = ppo.make_envs(args, backend, args.num_envs, device, for_eval=False)
    eval_envs = ppo.make_envs(args, backend, args.num_eval_envs, device, for_eval=True)
    raw_envs = envs
    try:
        if isinstance(envs, ppo.EnvWorkerPool):
            raw_envs = grad_mode_pool(args, envs)
        report(opts, args, backend, device, envs, eval_envs, raw_envs)
    finally:
        for e in {envs, eval_envs, raw_envs}:
            e.close()


class GradModeEnv(gym.Wrapper):
    """A CPU env made, reset and stepped outside torch.inference_mode, which ppo.py's env workers run in."""

    def __init__(self, make_env):
        with torch.inference_mode(False):
            super().__init__(make_env())

    def step(self, action):
        with torch.inference_mode(False):
            return self.env.step(action)

    def reset(self, **kwargs):
        with torch.inference_mode(False):
            return self.env.reset(**kwargs)


def grad_mode_pool(args, envs: "ppo.EnvWorkerPool"):
    """As many env workers as `envs` has, with the same envs each, but GradModeEnvs."""
    env_fns = [functools.partial(GradModeEnv, f) for f in ppo.cpu_env_fns(args, args.num_envs, for_eval=False)]
    pool = ppo.EnvWorkerPool(
        env_fns,
        [args.seed + w for w in range(len(envs.groups))],
        args.env_worker_timeout,
        name="raw CPU env worker",
        norm_obs=args.norm_obs,
    )
    pool.reset(args.seed)
    return pool


def report(opts, args, backend, device, envs, eval_envs, raw_envs):
    agent = ppo.Agent(envs, args.norm_obs).to(device)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)
    buf = ppo.Rollout.empty(
        args.num_steps, args.num_envs, envs.single_observation_space.shape, envs.single_action_space.shape, device
    )
    low, high = ppo.action_bounds(envs, device)
    random_actions = lambda n: low + (high - low) * torch.rand((n,) + low.shape, device=device)  # noqa: E731
    next_obs = envs.reset(seed=args.seed).to(device)
    next_done = torch.zeros(args.num_envs, device=device)
    rollout_threads = torch.get_num_threads()
    update_threads = len(os.sched_getaffinity(0)) if backend == "cpu" else rollout_threads
    raw_iters = max(1, opts.raw_steps // args.num_envs)
    seconds = Counter()

    def timed(key, fn):
        start = time.perf_counter()
        out = fn()
        seconds[key] += time.perf_counter() - start
        return out

    def raw():
        for _ in range(raw_iters):
            obs, _, term, trunc = raw_envs.raw_step(random_actions(args.num_envs))
        return obs.to(device), (term | trunc).to(device).float()

    def iteration(it):
        nonlocal next_obs, next_done
        if (it - 1) % args.eval_freq == 0:
            timed("eval", lambda: eval_envs.evaluate(agent, args.num_eval_steps, args.seed))
        agent.eval()
        next_obs, next_done, _, step_time = timed(
            "rollout", lambda: envs.rollout(agent, buf, next_obs, next_done, args)
        )
        seconds["env_step"] += step_time
        with torch.no_grad():
            advantages, returns = timed(
                "rollout",
                lambda: ppo.compute_gae(
                    buf.rewards,
                    buf.values,
                    buf.dones,
                    buf.final_values,
                    agent.get_value(next_obs).view(-1),
                    next_done,
                    args.gamma,
                    args.gae_lambda,
                    args.finite_horizon_gae,
                ),
            )
        agent.train()
        torch.set_num_threads(update_threads)
        timed("update", lambda: ppo.ppo_update(agent, optimizer, buf, advantages, returns, args))
        torch.set_num_threads(rollout_threads)
        if args.norm_obs:
            timed("update", lambda: agent.obs_norm.update(buf.obs.flatten(0, 1)))

    raw()  # warm-up
    for it in range(1, opts.iterations + 1):
        raw_obs, raw_done = timed("raw", raw)
        if raw_envs is envs:  # the raw steps moved the training envs on
            next_obs, next_done = raw_obs, raw_done
        iteration(it)
    timed("eval", lambda: eval_envs.evaluate(agent, args.num_eval_steps, args.seed))  # train() ends with one

    raw_steps = opts.iterations * raw_iters * args.num_envs
    train_time = seconds["rollout"] + seconds["update"] + seconds["eval"]
    raw_sps, train_sps = raw_steps / seconds["raw"], opts.iterations * args.batch_size / train_time
    print(
        f"{args.env_id}, {args.num_envs} envs, {opts.iterations} iterations: raw simulator {raw_sps:.0f} SPS, ppo.py "
        f"training {train_sps:.0f} SPS, ratio {train_sps / raw_sps:.2f}. Training time: rollout "
        f"{seconds['rollout'] / train_time:.0%} (stepping the envs {seconds['env_step'] / train_time:.0%}), update "
        f"{seconds['update'] / train_time:.0%}, evaluation {seconds['eval'] / train_time:.0%}"
    )


if __name__ == "__main__":
    main()
