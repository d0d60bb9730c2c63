"""User mistakes end in a one-line `error: ...` on stderr, a non-zero exit and no traceback; cheap ones fail fast."""

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import PPO_PATH, assert_user_error, run_ppo

TINY = (
    "--env-id PushCube-v1 --sim-backend cpu --num-steps 50 --num-minibatches 2 --num-eval-envs 1 --no-capture-video"
).split()


def copy_checkpoint(trained, tmp_path, name="final_ckpt.pt") -> Path:
    """A private copy of a fixture run's checkpoint, so that nothing is written beside the shared original."""
    dest = tmp_path / "given" / name
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(trained.run_dir / name, dest)
    return dest


def imported_modules(stderr: str) -> set[str]:
    """Module names from `python -X importtime` output."""
    mods = set()
    for line in stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            mods.add(line.rsplit("|", 1)[1].strip())
    return mods


# ------------------------------------------------------------------------------ validations before any env or ManiSkill
CHEAP = {
    "num_envs_0": (["--num-envs", "0"], ["--num-envs must be at least 1", "got 0"]),
    "num_eval_envs_0": (["--num-envs", "2", "--num-eval-envs", "0"], ["--num-eval-envs must be at least 1"]),
    "num_steps_0": (["--num-envs", "2", "--num-steps", "0"], ["--num-steps must be at least 1"]),
    "update_epochs_0": (["--num-envs", "2", "--update-epochs", "0"], ["--update-epochs must be at least 1"]),
    "eval_freq_0": (["--num-envs", "2", "--eval-freq", "0"], ["--eval-freq must be at least 1"]),
    "less_than_one_batch": (
        ["--num-envs", "2", "--num-steps", "50", "--total-timesteps", "99"],
        ["--total-timesteps 99", "less than one batch", "100"],
    ),
    "not_divisible": (
        ["--num-envs", "2", "--num-steps", "50", "--num-minibatches", "3", "--total-timesteps", "1000"],
        ["batch size 100", "not divisible by --num-minibatches 3"],
    ),
    "evaluate_without_checkpoint": (["--evaluate"], ["--evaluate", "--checkpoint"]),
    "rank_timeout_0": (
        ["--num-envs", "2", "--rank-timeout", "0"],
        ["--rank-timeout must be a positive number of seconds", "got 0.0"],
    ),
    "negative_env_worker_timeout": (
        ["--num-envs", "2", "--env-worker-timeout", "-1"],
        ["--env-worker-timeout must be a positive number of seconds", "got -1.0"],
    ),
    "negative_mean_l2_coef": (
        ["--num-envs", "2", "--mean-l2-coef", "-1e-3"],
        ["--mean-l2-coef must be 0 (off) or positive", "got -0.001"],
    ),
    "negative_mean_l2_growth": (
        ["--num-envs", "2", "--mean-l2-growth", "-0.5"],
        ["--mean-l2-growth must be 0 (off) or positive", "got -0.5"],
    ),
}


@pytest.mark.parametrize("case", list(CHEAP))
def test_cheap_validation_fails_before_maniskill_is_loaded(tmp_path, case):
    args, fragments = CHEAP[case]
    result = run_ppo(
        ["--env-id", "PushCube-v1", "--sim-backend", "cpu", *args],
        tmp_path,
        timeout=120,
        python_flags=("-X", "importtime"),
    )
    assert_user_error(result, *fragments)
    mods = imported_modules(result.stderr)
    assert "torch" in mods, "importtime output was not captured; the fail-fast check below would be vacuous"
    assert not {m for m in mods if m.startswith(("mani_skill", "sapien"))}, "ManiSkill was imported before failing"
    assert not (tmp_path / "runs").exists()


def test_help_into_a_pipe_whose_reader_left_ends_quietly(tmp_path):
    """`ppo.py --help | head`: once head has its lines, the help's next write ends ppo.py as SIGPIPE ends a Unix
    tool, with no BrokenPipeError traceback from tyro. The reader here leaves before the first write."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    with open(tmp_path / "stderr", "w+") as stderr:
        try:
            proc = subprocess.run(
                [sys.executable, str(PPO_PATH), "--help"],
                stdout=write_end,
                stderr=stderr,
                stdin=subprocess.DEVNULL,
                timeout=120,
            )
        finally:
            os.close(write_end)
        stderr.seek(0)
        err = stderr.read()
    assert proc.returncode == -signal.SIGPIPE, f"rc={proc.returncode}\n{err}"
    assert "Traceback" not in err and "BrokenPipeError" not in err, err


# ------------------------------------------------------------------------------------------------------- env id / mode
def test_unknown_env_id_suggests_the_close_match(tmp_path):
    result = run_ppo(
        "--env-id PushCub-v1 --num-envs 2 --num-steps 50 --total-timesteps 100 --num-minibatches 2".split(),
        tmp_path,
        timeout=120,
    )
    last = assert_user_error(result, "unknown --env-id", "PushCub-v1")
    assert "did you mean" in last and "PushCube-v1" in last
    assert not (tmp_path / "runs").exists()


def test_unknown_control_mode(tmp_path):
    result = run_ppo(
        [*TINY, "--num-envs", "1", "--total-timesteps", "50", "--control-mode", "bogus_mode"], tmp_path, timeout=180
    )
    assert_user_error(result, "--control-mode bogus_mode", "not supported by PushCube-v1", "pd_joint_delta_pos")


def test_no_vulkan_device(tmp_path):
    env = {"VK_ICD_FILENAMES": "/nonexistent.json", "VK_DRIVER_FILES": "/nonexistent.json"}
    result = run_ppo([*TINY, "--num-envs", "1", "--total-timesteps", "50"], tmp_path, env=env, timeout=180)
    assert_user_error(result, "Vulkan", "mesa-vulkan-drivers")
    assert "run runs/" not in result.stdout and "iter " not in result.stdout  # training never started
    assert not list(tmp_path.rglob("*.pt"))


@pytest.mark.slow
def test_runs_being_a_file_fails_fast(tmp_path):
    (tmp_path / "runs").write_text("not a directory")
    result = run_ppo(
        [*TINY, "--num-envs", "2", "--env-workers", "2", "--total-timesteps", "100"], tmp_path, timeout=120
    )
    assert_user_error(result, "cannot write the run directory", "runs/PushCube-v1__")
    assert "run runs/" not in result.stdout and "iter " not in result.stdout  # no env was built, no training began
    assert (tmp_path / "runs").read_text() == "not a directory"


# --------------------------------------------------------------------------------------------------------- checkpoints
def test_checkpoint_missing(tmp_path):
    result = run_ppo([*TINY, "--evaluate", "--checkpoint", "does/not/exist.pt"], tmp_path, timeout=120)
    assert_user_error(result, "does/not/exist.pt", "does not exist")
    assert not (tmp_path / "runs").exists()


def test_checkpoint_missing_when_training(tmp_path):
    result = run_ppo(
        [*TINY, "--num-envs", "1", "--total-timesteps", "50", "--checkpoint", "nope.pt"], tmp_path, timeout=120
    )
    assert_user_error(result, "nope.pt", "does not exist")
    assert not (tmp_path / "runs").exists()


def test_checkpoint_garbage_bytes(tmp_path):
    bad = tmp_path / "garbage.pt"
    bad.write_bytes(bytes(range(256)) * 17)
    result = run_ppo([*TINY, "--evaluate", "--checkpoint", str(bad)], tmp_path, timeout=120)
    assert_user_error(result, str(bad), "cannot be read")
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
@pytest.mark.parametrize("flag, fraction", [("--checkpoint", 0.5), ("--checkpoint", 0.05), ("--resume", 0.5)])
def test_checkpoint_truncated(tmp_path, trained_multi, flag, fraction):
    """Cut in its data or in its header; --checkpoint's file is read after the task's checks (for --evaluate as for
    training), --resume's before them."""
    data = copy_checkpoint(trained_multi, tmp_path).read_bytes()
    cut = tmp_path / "truncated.pt"
    cut.write_bytes(data[: int(len(data) * fraction)])
    extra = [*TINY, "--evaluate"] if flag == "--checkpoint" else ["--total-timesteps", "1000"]
    result = run_ppo([*extra, flag, str(cut)], tmp_path, timeout=120)
    assert_user_error(result, f"checkpoint {cut} cannot be read", "truncated")
    assert not (tmp_path / "runs").exists(), "a run directory was made for a run that cannot start"


def test_checkpoint_holding_a_non_dict(tmp_path):
    import torch

    path = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), path)
    result = run_ppo([*TINY, "--evaluate", "--checkpoint", str(path)], tmp_path, timeout=120)
    assert_user_error(result, str(path), "Tensor", "not a ppo.py checkpoint")


@pytest.mark.slow
def test_checkpoint_for_another_task_on_evaluate(tmp_path, trained_multi):
    ckpt = copy_checkpoint(trained_multi, tmp_path)
    args = [a if a != "PushCube-v1" else "PickCube-v1" for a in TINY]
    result = run_ppo([*args, "--evaluate", "--checkpoint", str(ckpt)], tmp_path, timeout=180)
    assert_user_error(result, "was made for observations", "--env-id")
    assert not ckpt.with_suffix(".eval.json").exists()


@pytest.mark.slow
def test_checkpoint_for_another_action_dim_on_train(tmp_path, trained_multi):
    ckpt = copy_checkpoint(trained_multi, tmp_path)
    result = run_ppo(
        [
            *TINY,
            "--num-envs",
            "1",
            "--total-timesteps",
            "50",
            "--control-mode",
            "pd_ee_delta_pos",
            "--checkpoint",
            str(ckpt),
        ],
        tmp_path,
        timeout=180,
    )
    last = assert_user_error(result, "was made for observations", "--control-mode")
    assert "actions" in last
    assert not list(tmp_path.rglob("events.out.tfevents.*"))  # failed before training began
    assert [p.name for p in tmp_path.rglob("*.pt")] == ["final_ckpt.pt"]  # only the given one


@pytest.mark.slow
def test_bare_state_dict_of_other_shapes(tmp_path, trained_multi):
    """An upstream-style bare agent state_dict has no recorded shapes: load_state_dict itself must fail cleanly."""
    import torch

    bare = tmp_path / "bare.pt"
    torch.save(torch.load(copy_checkpoint(trained_multi, tmp_path), weights_only=True)["agent"], bare)
    args = [a if a != "PushCube-v1" else "PickCube-v1" for a in TINY]
    result = run_ppo([*args, "--evaluate", "--checkpoint", str(bare)], tmp_path, timeout=180)
    assert_user_error(result, str(bare), "does not fit this agent")


# -------------------------------------------------------------------------------------------------------------- resume
def test_resume_missing_checkpoint_fails_before_maniskill(tmp_path):
    result = run_ppo(["--resume", "runs/gone/last_ckpt.pt"], tmp_path, timeout=120, python_flags=("-X", "importtime"))
    assert_user_error(result, "runs/gone/last_ckpt.pt", "does not exist")
    assert not {m for m in imported_modules(result.stderr) if m.startswith(("mani_skill", "sapien"))}
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_resume_does_not_combine_with_evaluate(tmp_path, trained_multi):
    ckpt = copy_checkpoint(trained_multi, tmp_path)
    result = run_ppo(["--resume", str(ckpt), "--evaluate"], tmp_path, timeout=120, python_flags=("-X", "importtime"))
    assert_user_error(result, "--resume", "--evaluate")
    assert not {m for m in imported_modules(result.stderr) if m.startswith(("mani_skill", "sapien"))}


@pytest.mark.slow
def test_resume_from_a_bare_state_dict(tmp_path, trained_multi):
    import torch

    bare = tmp_path / "bare.pt"
    torch.save(torch.load(copy_checkpoint(trained_multi, tmp_path), weights_only=True)["agent"], bare)
    result = run_ppo(["--resume", str(bare)], tmp_path, timeout=120)
    assert_user_error(result, str(bare), "no training state", "--checkpoint")


@pytest.mark.slow
def test_resume_of_a_finished_run_asks_for_more_timesteps_before_maniskill(tmp_path, trained_multi):
    ckpt = copy_checkpoint(trained_multi, tmp_path)  # 2 of 2 iterations done
    result = run_ppo(["--resume", str(ckpt)], tmp_path, timeout=120, python_flags=("-X", "importtime"))
    assert_user_error(result, str(ckpt), "has already trained 400 of --total-timesteps 400 steps", "--total-timesteps")
    mods = imported_modules(result.stderr)
    assert "torch" in mods, "importtime output was not captured; the fail-fast check below would be vacuous"
    assert not {m for m in mods if m.startswith(("mani_skill", "sapien"))}, "ManiSkill was loaded before failing"
    assert not list(ckpt.parent.glob("events.out.tfevents.*")) and not (tmp_path / "runs").exists()
