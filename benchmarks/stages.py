"""Where a checkpoint's deterministic policy stands in its task: for each episode, how many steps each of the task's
boolean info entries held (PickCube-v1: is_grasped, is_obj_placed, is_robot_static, success). An eval success_once
of 0 can hide a policy that grasps the cube and holds it at the goal but never keeps still there.

    python benchmarks/stages.py runs/<run>/ckpt_251.pt [more .pt files] [--env-id PickCube-v1] [--episodes 8]
"""

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import ppo  # noqa: E402


def make_env(env_id: str, control_mode=None):
    """One CPU ManiSkill env (batched tensors of one), made as ppo.py makes its envs."""
    kwargs = dict(control_mode=control_mode) if control_mode else {}
    return ppo.make_maniskill_env(env_id, 1, "cpu", dict(obs_mode="state", render_backend="sapien_cpu", **kwargs))


def stage_counts(agent, env, episodes: int, seed: int) -> dict[str, list[int]]:
    """{info entry: [steps it held in episode 0, 1, ...]} for every boolean entry of the task's info, over full
    episodes (the time limit) of the deterministic policy, episode i reset with seed + i."""
    from mani_skill.utils.gym_utils import find_max_episode_steps_value

    bounds, horizon = ppo.action_bounds(env.unwrapped, "cpu"), find_max_episode_steps_value(env)
    counts: dict[str, list[int]] = {}
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        held: dict[str, int] = {}
        for _ in range(horizon):
            with torch.no_grad():
                action = agent.get_action(obs.float(), deterministic=True)
            obs, _, _, _, info = env.step(torch.clamp(action, *bounds))
            for key, value in info.items():
                if torch.is_tensor(value) and value.dtype == torch.bool:
                    held[key] = held.get(key, 0) + int(value.item())
        for key, steps in held.items():
            counts.setdefault(key, []).append(steps)
    return counts


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", help="ppo.py checkpoints (runs/<run>/ckpt_*.pt)")
    parser.add_argument("--env-id", default="PickCube-v1")
    parser.add_argument("--control-mode", default=None, help="as the run was trained with (the task's default)")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--seed", type=int, default=1000, help="episode i is reset with seed + i")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    env = make_env(args.env_id, args.control_mode)
    print(f"{args.env_id}: the steps of each episode at which each info entry held")
    for path in args.checkpoints:
        agent = ppo.Agent(env.unwrapped)
        ppo.load_agent(agent, ppo.load_checkpoint(path), path, env.unwrapped)
        print(path)
        for key, steps in stage_counts(agent, env, args.episodes, args.seed).items():
            print(f"  {key:18s} {' '.join(f'{s:3d}' for s in steps)}   (held in {sum(s > 0 for s in steps)} of "
                  f"{len(steps)})")
    env.close()


if __name__ == "__main__":
    main()
