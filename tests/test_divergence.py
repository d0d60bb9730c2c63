"""Divergence: a loss that turns inf/NaN ends the run in one line naming the iteration, with the last good checkpoint
kept and nothing written from the diverged weights. A real PushCube-v1 CPU run."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from conftest import BASE, Result, run_ppo, single_run_dir

pytestmark = pytest.mark.slow  # a real training run


def assert_diverged_cleanly(result: Result, run_dir: Path, what: str):
    assert result.returncode != 0, result.describe()
    assert "Traceback" not in result.stderr, result.describe()
    last = result.last_stderr_line()
    assert last.startswith(f"error: training diverged in iteration 1: the {what}"), result.describe()
    ckpt_1 = run_dir / "ckpt_1.pt"
    assert f"last good checkpoint: {ckpt_1.relative_to(result.cwd)}" in last, last
    assert sorted(p.name for p in run_dir.glob("*.pt")) == ["ckpt_1.pt"]  # no final_ckpt.pt / last_ckpt.pt
    assert not list(run_dir.glob("*.tmp"))
    ckpt = torch.load(ckpt_1, weights_only=True)
    assert ckpt["iteration"] == 0
    assert all(torch.isfinite(v).all() for v in ckpt["agent"].values())
    assert "iter 1/" not in result.stdout  # the diverged iteration was not reported as done


# One in-process env (--num-envs 1): the check does not depend on the env path, and it is the cheaper start-up; how a
# run with env workers exits is covered by test_workers_and_signals.py.
def test_a_loss_that_overflows_stops_training_with_the_last_good_checkpoint(tmp_path):
    # lr 1e30 makes Adam's first steps move the weights by ~1e30: the next minibatch's loss is inf, and the weights in
    # memory are already ruined, so only a checkpoint from before them may remain. (The "gradients" and "parameters"
    # flags are hardly reachable from the CLI: the next minibatch's loss overflows first.)
    result = run_ppo(
        BASE + ["--num-envs", "1", "--total-timesteps", "100", "--learning-rate", "1e30"], tmp_path, timeout=180
    )
    assert_diverged_cleanly(result, single_run_dir(tmp_path), "loss")
