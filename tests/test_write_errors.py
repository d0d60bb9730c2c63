"""A write that fails mid-run (a full disk: /dev/full answers every write with ENOSPC; a quota: RLIMIT_FSIZE) ends the
run with one line naming the file, the reason and the last good checkpoint, for a checkpoint, an evaluation's json and
the TensorBoard events alike. Real PushCube-v1 CPU runs."""

from __future__ import annotations

import subprocess
import sys
import threading
import types

import pytest
import torch
from conftest import (
    BASE,
    PPO_PATH,
    WORKERS,
    LiveRun,
    Result,
    assert_no_survivors,
    assert_user_error,
    copy_run,
    num_worker_processes,
    run_ppo,
    stopped_run,
)


@pytest.mark.slow
def test_full_disk_at_a_checkpoint_stops_with_the_last_good_one(tmp_path):
    (tmp_path / "runs" / "full").mkdir(parents=True)  # an empty directory is no earlier run
    (tmp_path / "runs" / "full" / "ckpt_4.pt.tmp").symlink_to("/dev/full")  # where ckpt_4.pt is written first

    def wait_for_workers(live: LiveRun):
        live.wait_for("iter 1/", timeout=180)
        return len(num_worker_processes(live))

    stopped = stopped_run(
        tmp_path, WORKERS + ["--total-timesteps", "1000", "--eval-freq", "1", "--exp-name", "full"], wait_for_workers
    )
    last = assert_user_error(
        stopped.result,
        "cannot write runs/full/ckpt_4.pt (No space left on device)",
        "the last good checkpoint is runs/full/ckpt_3.pt",
    )
    assert stopped.result.stderr.strip() == last, stopped.result.describe()
    assert sorted(p.name for p in stopped.run_dir.iterdir() if not p.name.startswith("events.")) == [
        "ckpt_1.pt",
        "ckpt_2.pt",
        "ckpt_3.pt",
    ]  # the temporary file is gone, and no partial ckpt_4.pt
    assert torch.load(stopped.run_dir / "ckpt_3.pt", weights_only=True)["iteration"] == 2
    assert_no_survivors(stopped)


@pytest.mark.slow
def test_full_disk_at_the_eval_json_is_a_one_line_error(run_a, tmp_path):
    run_dir = copy_run(run_a[1], tmp_path)
    (run_dir / "final_ckpt.eval.json.tmp").symlink_to("/dev/full")
    result = run_ppo(
        BASE + ["--evaluate", "--checkpoint", f"runs/{run_dir.name}/final_ckpt.pt", "--no-save-trajectory"],
        tmp_path,
        timeout=120,
    )
    assert_user_error(result, f"cannot write runs/{run_dir.name}/final_ckpt.eval.json (No space left on device)")
    assert not (run_dir / "final_ckpt.eval.json").exists() and not list(run_dir.glob("*.tmp"))


@pytest.mark.slow
def test_file_size_quota_on_the_tensorboard_events_is_a_one_line_error(tmp_path):
    import resource

    limit = 6000  # bytes: the hyperparameters and a few iterations of scalars fit, the rest does not
    command = [
        sys.executable,
        str(PPO_PATH),
        *BASE,
        "--num-envs",
        "1",
        "--num-steps",
        "20",
        "--num-minibatches",
        "1",
        "--update-epochs",
        "1",
        "--total-timesteps",
        "1000",
        "--eval-freq",
        "1000",
        "--no-save-model",
        "--exp-name",
        "quota",
    ]
    proc = subprocess.run(
        command,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=180,
        preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)),
    )
    result = Result(proc.returncode, proc.stdout, proc.stderr, 0.0, tmp_path)
    events = list((tmp_path / "runs" / "quota").glob("events.out.tfevents.*"))
    assert len(events) == 1 and events[0].stat().st_size == limit, result.describe()
    last = assert_user_error(
        result, f"cannot write runs/quota/{events[0].name} (File too large)", "the last good checkpoint is none"
    )
    assert result.stderr.strip() == last, result.describe()  # not even the writer thread's traceback
    assert "done:" not in result.stdout


def test_a_write_the_tensorboard_thread_failed_last_is_raised_at_close(tmp_path, capsys, monkeypatch):
    """SummaryWriter.close does not raise what its writer thread failed to write: RunRecord keeps it and says so."""
    import ppo

    def in_a_thread(error: Exception):
        def fail():
            raise error

        thread = threading.Thread(target=fail)
        thread.start()
        thread.join()

    monkeypatch.setattr(threading, "excepthook", threading.excepthook)  # RunRecord sets its own: put it back after
    learner = types.SimpleNamespace(global_step=0, iteration=0)
    record = ppo.RunRecord(ppo.Args(), tmp_path / "run", learner, None, None, purge_step=None)
    in_a_thread(OSError(28, "No space left on device"))
    assert "Traceback" not in capsys.readouterr().err  # kept, not printed
    with pytest.raises(ppo.WriteError, match=r"cannot write .*events\.out\.tfevents.* \(No space left on device\)"):
        record.__exit__(None, None, None)
    in_a_thread(ValueError("not a write"))  # any other error of a thread keeps Python's own report
    assert "ValueError: not a write" in capsys.readouterr().err
