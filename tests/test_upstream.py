"""Upstream ManiSkill's workflow, unchanged: --exp-name names the run directory, --evaluate saves the evaluation
trajectories as demonstrations, --checkpoint starts a new run from the weights alone and --resume takes a new
--learning-rate. Real PushCube-v1 CPU runs, each in its own tmp cwd."""

from __future__ import annotations

import json
import shutil

import h5py
import pytest
import torch
from conftest import assert_user_error, read_scalars, run_ppo

# one in-process env (the cheapest start-up), 3 iterations of 50 steps, a checkpoint at each
TINY = (
    "--env-id PushCube-v1 --sim-backend cpu --num-envs 1 --num-steps 50 --num-minibatches 2 --update-epochs 2 "
    "--num-eval-envs 1 --eval-freq 1 --no-capture-video --seed 2"
).split()
LR = 3e-4


@pytest.fixture(scope="module")
def annealed(tmp_path_factory):
    """runs/annealed: 3 iterations with --anneal-lr, so that its last optimizer state holds lr / 3."""
    cwd = tmp_path_factory.mktemp("annealed")
    result = run_ppo(TINY + ["--total-timesteps", "150", "--anneal-lr", "--exp-name", "annealed"], cwd)
    assert result.returncode == 0, result.describe()
    return cwd, cwd / "runs" / "annealed"


# ---------------------------------------------------------------------------------------------------- 1. --exp-name
@pytest.mark.slow
def test_exp_name_is_the_run_directory(annealed):
    cwd, run_dir = annealed
    assert sorted(p.name for p in (cwd / "runs").iterdir()) == ["annealed"]
    assert {"ckpt_1.pt", "ckpt_2.pt", "ckpt_3.pt", "final_ckpt.pt"} <= {p.name for p in run_dir.iterdir()}
    assert list(run_dir.glob("events.out.tfevents.*"))


@pytest.mark.slow
def test_exp_name_of_an_existing_run_is_refused(annealed, tmp_path):
    cwd = tmp_path / "again"
    shutil.copytree(annealed[0] / "runs", cwd / "runs")
    before = {p.name: p.stat().st_mtime_ns for p in (cwd / "runs" / "annealed").iterdir()}
    result = run_ppo(TINY + ["--total-timesteps", "50", "--exp-name", "annealed"], cwd, timeout=120)
    assert_user_error(result, "runs/annealed already holds a run", "--resume runs/annealed/final_ckpt.pt", "--exp-name")
    assert {p.name: p.stat().st_mtime_ns for p in (cwd / "runs" / "annealed").iterdir()} == before


@pytest.mark.slow
def test_exp_name_of_a_directory_with_only_tensorboard_logs_is_refused(annealed, tmp_path):
    (tmp_path / "runs" / "logs").mkdir(parents=True)
    events = next(annealed[1].glob("events.out.tfevents.*"))
    shutil.copy(events, tmp_path / "runs" / "logs")
    result = run_ppo(TINY + ["--total-timesteps", "50", "--exp-name", "logs"], tmp_path, timeout=120)
    assert_user_error(result, "runs/logs already holds a run's TensorBoard logs", "--exp-name")
    assert [p.name for p in (tmp_path / "runs" / "logs").iterdir()] == [events.name]


# ------------------------------------------------------------------------------------------ 3. --checkpoint PATH
@pytest.fixture(scope="module")
def from_checkpoint(annealed):
    """A new run (without --anneal-lr) from the annealed run's final checkpoint."""
    cwd, run_dir = annealed
    result = run_ppo(
        TINY + ["--total-timesteps", "100", "--exp-name", "fresh", "--checkpoint", str(run_dir / "final_ckpt.pt")], cwd
    )
    assert result.returncode == 0, result.describe()
    return cwd / "runs" / "fresh"


@pytest.mark.slow
def test_checkpoint_starts_a_new_run_with_a_fresh_optimizer(annealed, from_checkpoint):
    saved = torch.load(annealed[1] / "final_ckpt.pt", weights_only=True)
    assert saved["optimizer"]["param_groups"][0]["lr"] == pytest.approx(LR / 3)  # what used to leak into new runs
    first = torch.load(from_checkpoint / "ckpt_1.pt", weights_only=True)  # written before the new run's first update
    assert first["optimizer"]["state"] == {}, "Adam's moments came from the other run"
    assert first["optimizer"]["param_groups"][0]["lr"] == LR
    assert all(torch.equal(first["agent"][k], saved["agent"][k]) for k in saved["agent"])  # but its weights
    assert first["global_step"] == 0 and first["iteration"] == 0


@pytest.mark.slow
def test_checkpoint_trains_at_the_given_learning_rate(from_checkpoint):
    assert [v for _, v in read_scalars(from_checkpoint)["charts/learning_rate"]] == pytest.approx([LR, LR])


# --------------------------------------------------------------------------------------- 4. --resume --learning-rate
@pytest.mark.slow
def test_resume_trains_at_a_new_learning_rate(annealed, tmp_path):
    shutil.copytree(annealed[0] / "runs" / "annealed", tmp_path / "runs" / "annealed")
    result = run_ppo(["--resume", "runs/annealed/ckpt_2.pt", "--no-anneal-lr", "--learning-rate", "1e-4"], tmp_path)
    assert result.returncode == 0, result.describe()
    lr = dict(read_scalars(tmp_path / "runs" / "annealed")["charts/learning_rate"])
    assert lr[50] == pytest.approx(LR)  # iteration 1, from the original run
    assert [lr[100], lr[150]] == pytest.approx([1e-4, 1e-4])  # iterations 2 and 3, resumed


# ------------------------------------------------------------------------------- 2. --evaluate saves trajectories
EVAL = ["--env-id", "PushCube-v1", "--sim-backend", "cpu", "--num-eval-envs", "2", "--env-workers", "2", "--evaluate"]


@pytest.fixture(scope="module")
def evaluated(annealed, tmp_path_factory):
    """--evaluate of the annealed run's final checkpoint (a private copy), 2 eval envs in 2 CPU env workers."""
    cwd = tmp_path_factory.mktemp("evaluated")
    ckpt = cwd / "runs" / "annealed" / "final_ckpt.pt"
    ckpt.parent.mkdir(parents=True)
    shutil.copy(annealed[1] / "final_ckpt.pt", ckpt)
    result = run_ppo(EVAL + ["--checkpoint", "runs/annealed/final_ckpt.pt"], cwd)
    assert result.returncode == 0, result.describe()
    return cwd, ckpt.parent / "test_videos", json.loads(ckpt.with_suffix(".eval.json").read_text())


@pytest.mark.slow
def test_evaluate_saves_one_trajectory_that_maniskill_reads(evaluated):
    from mani_skill.trajectory.dataset import ManiSkillTrajectoryDataset
    from mani_skill.utils.io_utils import load_json

    _, out, metrics = evaluated
    assert sorted(p.name for p in out.iterdir()) == ["trajectory.h5", "trajectory.json"]  # the envs' parts merged
    meta = load_json(str(out / "trajectory.json"))
    assert meta["env_info"]["env_id"] == "PushCube-v1"
    assert meta["source_type"] == "rl"
    episodes = meta["episodes"]
    assert [e["episode_id"] for e in episodes] == [0, 1]
    assert sorted(e["episode_seed"] for e in episodes) == [1, 2]  # --seed 1 for eval env 0, 2 for env 1
    assert all(e["elapsed_steps"] == 50 for e in episodes)
    dataset = ManiSkillTrajectoryDataset(str(out / "trajectory.h5"), load_count=-1)
    assert len(dataset) == 2 * 50
    with h5py.File(out / "trajectory.h5") as f:
        returns = [float(f[f"traj_{e['episode_id']}"]["rewards"][:].sum()) for e in episodes]
        assert all(f[f"traj_{e['episode_id']}"]["actions"].shape == (50, 8) for e in episodes)
    assert metrics["num_episodes"] == 2
    assert sum(returns) / 2 == pytest.approx(metrics["return"], rel=1e-5)  # the episodes that were evaluated


@pytest.mark.slow
def test_evaluate_again_keeps_the_earlier_trajectory(evaluated):
    cwd, out, _ = evaluated
    before = (out / "trajectory.h5").stat().st_mtime_ns
    result = run_ppo(EVAL + ["--checkpoint", "runs/annealed/final_ckpt.pt"], cwd, timeout=120)
    assert_user_error(
        result, "test_videos/trajectory.h5 holds the trajectories of an earlier evaluation", "--no-save-trajectory"
    )
    assert (out / "trajectory.h5").stat().st_mtime_ns == before


@pytest.mark.slow
def test_no_save_trajectory_saves_none(annealed, tmp_path):
    ckpt = tmp_path / "final_ckpt.pt"
    shutil.copy(annealed[1] / "final_ckpt.pt", ckpt)
    result = run_ppo(EVAL + ["--checkpoint", str(ckpt), "--no-save-trajectory"], tmp_path, timeout=180)
    assert result.returncode == 0, result.describe()
    assert (tmp_path / "final_ckpt.eval.json").is_file()
    assert not (tmp_path / "test_videos").exists()


# ------------------------------------------------------------------------------- 8. checkpoints of pickled objects
def pickled_payloads():
    """What torch's weights-only unpickler refuses, in its two wordings: a global of a module it blocks (os.system is
    posix.system), and any other global it does not allow."""
    import os
    from fractions import Fraction

    return {"posix.system": os.system, "fractions.Fraction": Fraction(1, 3)}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(pickled_payloads()))
def test_checkpoint_with_a_pickled_object_is_refused_without_advice_to_unpickle(annealed, tmp_path, name):
    ckpt = torch.load(annealed[1] / "final_ckpt.pt", weights_only=True)
    path = tmp_path / "pickled.pt"
    torch.save(dict(ckpt, note=pickled_payloads()[name]), path)
    result = run_ppo(EVAL + ["--checkpoint", str(path)], tmp_path, timeout=120)
    last = assert_user_error(result, str(path), f"holds pickled Python objects ({name})", "loads weights only")
    assert result.stderr.strip() == last and len(last) < 300, result.describe()
    for advice in ("weights_only", "safe_globals", "Re-running", "will likely succeed"):
        assert advice not in result.stderr, last
    assert not (tmp_path / "test_videos").exists()


def test_the_refusal_does_not_depend_on_torchs_wording(monkeypatch, capsys, tmp_path):
    import pickle

    import ppo

    path = tmp_path / "pickled.pt"
    torch.save(dict(agent={}, note=pickled_payloads()["posix.system"]), path)

    def load(*args, **kwargs):  # a torch of other words: only the exception's type is the same
        raise pickle.UnpicklingError("Ladeversuch abgelehnt. Mit weights_only=False erneut versuchen.")

    monkeypatch.setattr(torch, "load", load)
    with pytest.raises(SystemExit):
        ppo.load_checkpoint(str(path))
    err = capsys.readouterr().err
    assert err.startswith(
        f"error: checkpoint {path} holds pickled Python objects (posix.system), not only tensors; "
        "ppo.py loads weights only"
    ), err
    assert len(err.splitlines()) == 1 and "weights_only" not in err and "Ladeversuch" not in err
