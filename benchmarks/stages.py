"""Where a checkpoint's deterministic policy stands in its task: for each episode, how many steps each of the task's
boolean info entries held (PickCube-v1: is_grasped, is_obj_placed, is_robot_static, success), and, at the steps one
entry held (--joints-when, default is_obj_placed), how fast each of the robot's joints moved and what the policy
commanded. An eval success_once of 0 can hide a policy that grasps the cube and holds it at the goal but never keeps
still there, and the joint speeds say which joint keeps moving.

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


def run_episodes(agent, env, episodes: int, seed: int) -> list[dict[str, torch.Tensor]]:
    """Full episodes (the time limit) of the deterministic policy, episode i reset with seed + i; for each, per step:
    every boolean and scalar float entry of the task's info, "joint_speeds" (|velocity| of each robot joint after the
    step) and "actions" (as the env received them, clipped to the bounds)."""
    from mani_skill.utils.gym_utils import find_max_episode_steps_value

    bounds, horizon = ppo.action_bounds(env.unwrapped, "cpu"), find_max_episode_steps_value(env)
    out = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        steps: dict[str, list[torch.Tensor]] = {}
        for _ in range(horizon):
            with torch.no_grad():
                action = torch.clamp(agent.get_action(obs.float(), deterministic=True), *bounds)
            obs, _, _, _, info = env.step(action)
            record = {
                k: v.view(-1)[0]
                for k, v in info.items()
                if torch.is_tensor(v) and v.numel() == 1 and (v.dtype == torch.bool or v.is_floating_point())
            }
            record.update(joint_speeds=env.unwrapped.agent.robot.get_qvel()[0].abs(), actions=action[0])
            for key, value in record.items():
                steps.setdefault(key, []).append(value)
        out.append({key: torch.stack(values) for key, values in steps.items()})
    return out


def stage_counts(episodes: list[dict[str, torch.Tensor]]) -> dict[str, list[int]]:
    """{info entry: [steps it held in episode 0, 1, ...]} for every boolean entry of the task's info."""
    return {key: [int(e[key].sum()) for e in episodes] for key, v in episodes[0].items() if v.dtype == torch.bool}


def float_minima(episodes: list[dict[str, torch.Tensor]]) -> dict[str, list[float]]:
    """{info entry: [its least value in episode 0, 1, ...]} for every scalar float entry of the task's info
    (PokeCube-v1's head_to_cube_dist and angle_diff: how near the policy came to a stage it never reached)."""
    keys = [k for k, v in episodes[0].items() if v.dim() == 1 and v.is_floating_point()]
    return {key: [float(e[key].min()) for e in episodes] for key in keys}


def when_held(episodes: list[dict[str, torch.Tensor]], entry: str) -> tuple[int, torch.Tensor, torch.Tensor]:
    """At the steps `entry` held, over all episodes: their number, the median speed of each joint and the mean
    action (None where it held at no step)."""
    held = torch.cat([e[entry] for e in episodes])
    if not held.any():
        return 0, None, None
    speeds, actions = (torch.cat([e[key] for e in episodes])[held] for key in ("joint_speeds", "actions"))
    return int(held.sum()), speeds.median(0).values, actions.mean(0)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", help="ppo.py checkpoints (runs/<run>/ckpt_*.pt)")
    parser.add_argument("--env-id", default="PickCube-v1")
    parser.add_argument("--control-mode", default=None, help="as the run was trained with (the task's default)")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--seed", type=int, default=1000, help="episode i is reset with seed + i")
    parser.add_argument(
        "--joints-when",
        default="is_obj_placed",
        help="the info entry at whose steps joint speeds and actions are summarised",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    env = make_env(args.env_id, args.control_mode)
    print(f"{args.env_id}: the steps of each episode at which each info entry held")
    for path in args.checkpoints:
        ckpt = ppo.load_checkpoint(path)
        agent = ppo.Agent(env.unwrapped, norm_obs="obs_norm.mean" in ckpt["agent"])
        ppo.load_agent(agent, ckpt, path, env.unwrapped)
        print(path)
        episodes = run_episodes(agent, env, args.episodes, args.seed)
        for key, steps in stage_counts(episodes).items():
            print(
                f"  {key:18s} {' '.join(f'{s:3d}' for s in steps)}   (held in {sum(s > 0 for s in steps)} of "
                f"{len(steps)})"
            )
        for key, minima in float_minima(episodes).items():
            print(f"  {key:18s} {' '.join(f'{m:.3f}' for m in minima)}   (least in each episode)")
        if args.joints_when not in episodes[0]:
            print(f"  (no info entry {args.joints_when!r}: no joint speeds)")
            continue
        steps, speeds, actions = when_held(episodes, args.joints_when)
        if steps:
            print(
                f"  at the {steps} steps {args.joints_when} held:\n"
                f"    median joint speed (rad/s) {' '.join(f'{v:5.2f}' for v in speeds.tolist())}\n"
                f"    mean action                {' '.join(f'{v:5.2f}' for v in actions.tolist())}"
            )
    env.close()


if __name__ == "__main__":
    main()
