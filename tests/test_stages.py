"""benchmarks/stages.py: the per-episode step counts of a task's boolean info entries and the least values of its
float ones, for the policy of a checkpoint."""

from __future__ import annotations

import sys

import pytest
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


@pytest.fixture(scope="module")
def standing_still():
    """Two episodes (reset seeds 0 and 1) of StandStill on PickCube-v1."""
    env = stages.make_env("PickCube-v1")
    try:
        return stages.run_episodes(StandStill(), env, episodes=2, seed=0)
    finally:
        env.close()


def test_counts_the_steps_each_entry_held_per_episode(standing_still):
    counts = stages.stage_counts(standing_still)
    assert {"is_grasped", "is_obj_placed", "is_robot_static", "success"} <= set(counts)
    assert all(len(steps) == 2 for steps in counts.values())
    assert counts["is_robot_static"] == [50, 50]  # every step of both 50-step episodes
    assert counts["is_grasped"] == [0, 0] and counts["success"] == [0, 0]


def test_joint_speeds_are_read_at_the_steps_an_entry_held(standing_still):
    # is_robot_static: every arm joint slower than 0.2 rad/s (the last two joints are the fingers)
    steps, speeds, actions = stages.when_held(standing_still, "is_robot_static")
    assert steps == 100 and speeds.shape == (9,) and (speeds[:-2] < 0.2).all()
    assert torch.equal(actions, torch.zeros(8))
    # the steps are picked by the entry: held nowhere, nothing to summarise
    assert stages.when_held(standing_still, "is_grasped")[0] == 0


def test_float_entries_give_each_episode_its_least_value():
    """PokeCube-v1 reports how far the peg's head is from the cube: standing still, it never comes near to fit."""
    env = stages.make_env("PokeCube-v1")
    try:
        episodes = stages.run_episodes(StandStill(), env, episodes=1, seed=0)
    finally:
        env.close()
    minima = stages.float_minima(episodes)
    assert {"head_to_cube_dist", "angle_diff"} <= set(minima) and "is_peg_cube_fit" not in minima
    assert minima["head_to_cube_dist"][0] == pytest.approx(float(episodes[0]["head_to_cube_dist"].min()))
    assert minima["head_to_cube_dist"][0] > 0.025 and stages.stage_counts(episodes)["is_peg_cube_fit"] == [0]


def test_reads_a_checkpoint_and_prints_a_line_per_entry(tmp_path, capsys):
    env = stages.make_env("PickCube-v1")
    torch.save(dict(agent=ppo.Agent(env.unwrapped).state_dict()), tmp_path / "ckpt.pt")
    env.close()
    stages.main([str(tmp_path / "ckpt.pt"), "--episodes", "1", "--joints-when", "is_robot_static"])
    out = capsys.readouterr().out
    success = next(line for line in out.splitlines() if line.split()[:1] == ["success"])
    assert success.endswith("of 1)") and 0 <= int(success.split()[1]) <= 50
    static = int(next(line for line in out.splitlines() if line.split()[:1] == ["is_robot_static"]).split()[1])
    assert static > 0  # an untrained policy's actions are near 0: the arm keeps almost still
    speeds = next(line for line in out.splitlines() if "median joint speed" in line)
    assert f"at the {static} steps is_robot_static held" in out and len(speeds.split()[4:]) == 9
