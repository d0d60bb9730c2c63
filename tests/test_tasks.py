"""Tasks other than PushCube: whole-episode evaluation by default (a horizon-100 task reaches eval metrics with no
--num-eval-steps; a task without a success criterion shows its return), and a two-robot task, whose actions are a
Dict, training on CPU env workers and evaluating its checkpoint."""

import json
import math
import os
import signal
import threading
import time

import pytest
import torch

import ppo
from conftest import read_scalars, run_ppo, single_run_dir

SHORT = ["--sim-backend", "cpu", "--num-envs", "2", "--env-workers", "2", "--num-steps", "20", "--total-timesteps",
         "40", "--num-minibatches", "2", "--num-eval-envs", "2", "--eval-freq", "1", "--no-capture-video"]


@pytest.fixture(scope="module")
def registered():
    import mani_skill.envs  # noqa: F401  (registers the tasks)


@pytest.mark.parametrize("env_id, given, expected, said", [
    ("PushT-v1", None, 100, None),  # its horizon
    ("PushCube-v1", None, 50, None),
    ("Empty-v1", None, 1000, "note: evaluations stop at 1000 steps, not Empty-v1's 200000"),  # the cap, said
    ("PushT-v1", 30, 30, "WARNING: --num-eval-steps 30 is below PushT-v1's max episode steps (100)"),
    ("PushT-v1", 150, 150, None),  # a given value wins
])
def test_eval_steps_default_to_the_tasks_whole_episode(registered, capsys, env_id, given, expected, said):
    args = ppo.Args(env_id=env_id, num_eval_steps=given)
    ppo.check_eval_steps(args)
    assert args.num_eval_steps == expected
    out = capsys.readouterr().out
    assert (said in out) if said else out == "", out


def test_a_horizon_100_task_reaches_eval_metrics_with_the_defaults(tmp_path):
    result = run_ppo(["--env-id", "PushT-v1", *SHORT], tmp_path, timeout=300)
    assert result.returncode == 0, result.describe()
    assert "WARNING" not in result.stdout
    scalars = read_scalars(single_run_dir(tmp_path))
    assert [s for s, _ in scalars["eval/success_once"]] == [0, 40]  # iteration 1 and after the last
    assert all(math.isfinite(v) for _, v in scalars["eval/success_once"] + scalars["eval/return"])
    assert [v for _, v in scalars["eval/episode_len"]] == [100.0, 100.0]  # whole episodes
    assert "eval success_once nan" not in result.stdout.split("\n", 2)[-1]


def test_a_task_without_a_success_criterion_shows_its_eval_return(tmp_path):
    result = run_ppo(["--env-id", "MS-CartpoleBalance-v1", *SHORT, "--num-eval-envs", "1"], tmp_path, timeout=300)
    assert result.returncode == 0, result.describe()
    done = result.stdout.strip().splitlines()[-1]
    assert done.startswith("done: 40 steps in") and " eval return " in done and "nan" not in done, done
    scalars = read_scalars(single_run_dir(tmp_path))
    assert "eval/success_once" not in scalars
    assert [v for _, v in scalars["eval/episode_len"]] == [1000.0, 1000.0]


@pytest.fixture(scope="module")
def two_robots(tmp_path_factory):
    """TwoRobotPickCube-v1 (two Pandas: a Dict of two 8-dim actions) on 2 CPU env workers, then --evaluate."""
    cwd = tmp_path_factory.mktemp("two_robots")
    trained = run_ppo(["--env-id", "TwoRobotPickCube-v1", *SHORT, "--exp-name", "two"], cwd, timeout=300)
    assert trained.returncode == 0, trained.describe()
    evaluated = run_ppo(["--env-id", "TwoRobotPickCube-v1", "--sim-backend", "cpu", "--num-eval-envs", "2",
                         "--evaluate", "--checkpoint", "runs/two/final_ckpt.pt"], cwd, timeout=300)
    assert evaluated.returncode == 0, evaluated.describe()
    return cwd / "runs" / "two"


def test_a_two_robot_task_trains_on_cpu_env_workers(two_robots):
    ckpt = torch.load(two_robots / "final_ckpt.pt", weights_only=True)
    assert ckpt["act_shape"] == [16] and ckpt["global_step"] == 40  # the two arms' actions as one flat vector
    assert ckpt["agent"]["actor_logstd"].shape == (1, 16)


def test_a_two_robot_checkpoint_evaluates_with_its_trajectory(two_robots):
    import h5py

    metrics = json.loads((two_robots / "final_ckpt.eval.json").read_text())
    assert metrics["num_episodes"] == 2 and math.isfinite(metrics["success_once"])
    with h5py.File(two_robots / "test_videos" / "trajectory.h5") as f:
        assert f["traj_0"]["actions"].shape == (100, 16)  # the two arms' actions as the policy gives them


def test_a_long_evaluation_gets_a_longer_hung_worker_check():
    """--env-worker-timeout is for one answer of a rollout's size; an evaluation of 300 steps waits 3 times as long
    (a 1,000-step evaluation recording video on CPU takes minutes)."""
    from test_envs import make_pushcube

    _, envs = make_pushcube(2)
    try:
        envs.reset(seed=0)
        envs.timeout = 1.0
        # stopped once its evaluation is under way (300 steps of 2 envs: over a second); the policy reached it first
        threading.Timer(0.3, os.kill, (envs.processes[1].pid, signal.SIGSTOP)).start()
        start = time.time()
        with pytest.raises(ppo.EnvWorkerError, match=r"did not answer within 3s \(--env-worker-timeout\)"):
            envs.evaluate(ppo.Agent(envs), 300, seed=0)
        assert time.time() - start >= 3
    finally:
        envs.close()
