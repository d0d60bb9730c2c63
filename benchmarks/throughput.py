"""Raw simulator throughput against ppo.py's training throughput, for the same task, envs and wrappers.

    python benchmarks/throughput.py --env-id PushCube-v1 [--iterations 50] [--raw-steps 800] [-- ppo.py flags]

This machine's speed drifts by 20-40% within minutes, more than the effects measured, so the three figures are taken
in turns, in one process, over the same envs (same backend, num_envs, wrappers and reconfiguration as ppo.py builds):

- raw, workers together: `--raw-steps` env steps of random actions through envs.step, which waits for every CPU worker
  at every step as gymnasium's AsyncVectorEnv does. The ratio divides by this.
- raw, each worker on its own: the same, but each worker is sent its next random actions as soon as its own step is
  back, as ppo.py's rollout steps them: the ceiling for the trainer ("trainer efficiency" divides by this).
- training: one ppo.py iteration built from ppo.py's own functions as train() calls them (collect_rollout,
  compute_gae, ppo_update with every core, and evaluate at iteration 1, every --eval-freq and after the last), so the
  periodic evaluation is included; start-up, TensorBoard writes and checkpoints are not.

and this repeats `--iterations` times (the default 50 evaluates 3 times, near a full run's share). Printed: SPS of each,
the ratio, the efficiency, and where the training time went.
"""

import argparse
import os
import sys
import time
from collections import Counter
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import ppo  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="PushCube-v1")
    parser.add_argument("--iterations", type=int, default=50, help="training iterations, each beside raw steps")
    parser.add_argument("--raw-steps", type=int, default=800, help="env steps (all envs) of each raw kind per iteration")
    parser.add_argument("ppo_flags", nargs="*", help="extra ppo.py flags (after --)")
    opts = parser.parse_args()

    import tyro

    args = tyro.cli(ppo.Args, args=["--env-id", opts.env_id, *opts.ppo_flags])
    args, backend = ppo.resolve_args(args, torch.cuda.is_available())
    device = torch.device("cuda" if backend == "gpu" else "cpu")
    torch.distributions.Distribution.set_default_validate_args(False)  # as main() does
    if backend == "cpu":
        torch.set_num_threads(1)
    envs = ppo.make_envs(args, backend, args.num_envs, for_eval=False)
    eval_envs = ppo.make_envs(args, backend, args.num_eval_envs, for_eval=True)
    try:
        report(opts, args, backend, device, envs, eval_envs)
    finally:
        envs.close()
        eval_envs.close()


def report(opts, args, backend, device, envs, eval_envs):
    agent = ppo.Agent(envs).to(device)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)
    buf = ppo.Rollout.empty(args.num_steps, args.num_envs, envs.single_observation_space.shape,
                            envs.single_action_space.shape, device)
    bounds = ppo.action_bounds(envs, device)
    low, high = bounds
    random_actions = lambda n: low + (high - low) * torch.rand((n,) + low.shape, device=device)  # noqa: E731
    next_obs, _ = envs.reset(seed=args.seed)
    eval_envs.reset(seed=args.seed)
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

    def raw_together():
        for _ in range(raw_iters):
            obs, _, term, trunc, _ = envs.step(random_actions(args.num_envs))
        return obs.to(device), (term | trunc).to(device).float()

    def raw_each_worker():
        obs, done = next_obs.clone(), next_done.clone()
        for i, group in enumerate(envs.groups):
            envs.send(i, random_actions(group.stop - group.start))
        for t in range(raw_iters):
            for i, group in enumerate(envs.groups):
                o, _, term, trunc, _ = envs.recv(i)
                obs[group], done[group] = o.to(device), (term | trunc).to(device).float()
                if t + 1 < raw_iters:
                    envs.send(i, random_actions(group.stop - group.start))
        return obs, done

    def iteration(it):
        nonlocal next_obs, next_done
        if (it - 1) % args.eval_freq == 0:
            timed("eval", lambda: ppo.evaluate(agent, eval_envs, args.num_eval_steps, device))
        agent.eval()
        next_obs, next_done, _, wait = timed("rollout", lambda: ppo.collect_rollout(
            agent, envs, buf, next_obs, next_done, args, bounds, device))
        seconds["wait"] += wait
        with torch.no_grad():
            advantages, returns = timed("rollout", lambda: ppo.compute_gae(
                buf.rewards, buf.values, buf.dones, buf.final_values, agent.get_value(next_obs).view(-1), next_done,
                args.gamma, args.gae_lambda, args.finite_horizon_gae))
        agent.train()
        torch.set_num_threads(update_threads)
        timed("update", lambda: ppo.ppo_update(agent, optimizer, buf, advantages, returns, args))
        torch.set_num_threads(rollout_threads)

    raw_together()  # warm-up
    for it in range(1, opts.iterations + 1):
        next_obs, next_done = timed("raw_together", raw_together)
        next_obs, next_done = timed("raw_each_worker", raw_each_worker)
        iteration(it)
    timed("eval", lambda: ppo.evaluate(agent, eval_envs, args.num_eval_steps, device))  # train() ends with one

    raw_steps = opts.iterations * raw_iters * args.num_envs
    train_time = seconds["rollout"] + seconds["update"] + seconds["eval"]
    together, each, train = (raw_steps / seconds["raw_together"], raw_steps / seconds["raw_each_worker"],
                             opts.iterations * args.batch_size / train_time)
    print(f"{args.env_id}, {args.num_envs} envs in {len(envs.groups)} group(s), {opts.iterations} iterations: raw "
          f"simulator {together:.0f} SPS with all workers stepped together, {each:.0f} with each stepped on its own; "
          f"ppo.py training {train:.0f} SPS. Ratio {train / together:.2f}, trainer efficiency {train / each:.2f}. "
          f"Training time: rollout {seconds['rollout'] / train_time:.0%} (waiting for the envs "
          f"{seconds['wait'] / train_time:.0%}), update {seconds['update'] / train_time:.0%}, evaluation "
          f"{seconds['eval'] / train_time:.0%}")


if __name__ == "__main__":
    main()
