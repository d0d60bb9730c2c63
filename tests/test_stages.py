"""benchmarks/stages.py: the per-episode step counts of a task's boolean info entries, for the policy of a
checkpoint."""

from __future__ import annotations

import sys

import torch

from conftest import REPO

sys.path.insert(0, str(REPO / "benchmarks"))
import stages  # noqa: E402

import ppo  # noqa: E402


class StandStill:
    """A policy whose every action is zero: the Panda holds its start pose and never closes on the cube."""

    def get_action(self, obs, deterministic=False):
        assert deterministic
        return torch.zeros(obs.shape[0], 8)


def test_counts_the_steps_each_entry_held_per_episode():
    env = stages.make_env("PickCube-v1")
    try:
        counts = stages.stage_counts(StandStill(), env, episodes=2, seed=0)
    finally:
        env.close()
    assert {"is_grasped", "is_obj_placed", "is_robot_static", "success"} <= set(counts)
    assert all(len(steps) == 2 for steps in counts.values())
    assert counts["is_robot_static"] == [50, 50]  # every step of both 50-step episodes
    assert counts["is_grasped"] == [0, 0] and counts["success"] == [0, 0]


def test_reads_a_checkpoint_and_prints_a_line_per_entry(tmp_path, capsys):
    env = stages.make_env("PickCube-v1")
    torch.save(dict(agent=ppo.Agent(env.unwrapped).state_dict()), tmp_path / "ckpt.pt")
    env.close()
    stages.main([str(tmp_path / "ckpt.pt"), "--episodes", "1"])
    out = capsys.readouterr().out
    success = next(line for line in out.splitlines() if line.split()[:1] == ["success"])
    assert success.endswith("of 1)") and 0 <= int(success.split()[1]) <= 50
