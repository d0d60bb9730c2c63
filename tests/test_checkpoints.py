"""Checkpoints and --resume: what a checkpoint holds (the run's state, its RNG states), that a resumed run continues
the interrupted one in its directory, optimizer, schedules and TensorBoard curves as if never stopped, that a finished
run resumes to a larger total, also with another batch size, and that no temporary file outlives a write. Real
PushCube-v1 CPU runs; A (4 iterations), B (A's command, interrupted) and the extended A are session fixtures in
conftest.py."""

from __future__ import annotations

import re
from types import SimpleNamespace

import pytest
import torch
from conftest import (
    BATCH,
    ITER_LINE,
    SESSION_START,
    copy_run,
    read_scalars,
    run_dirs,
    run_ppo,
)


def adam_steps(ckpt) -> set[float]:
    return {float(s["step"]) for s in ckpt["optimizer"]["state"].values()}


def assert_same_tensors(a: dict, b: dict):
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"tensors differ: {different}"


def raw_steps(run_dir, tag: str) -> list[int]:
    """The steps of `tag` in every event file of run_dir as written, before TensorBoard drops a restart's overlap."""
    return [step for step, _ in read_scalars(run_dir, raw=True)[tag]]


# ---------------------------------------------------------------------------------------------- resume after a stop
@pytest.mark.slow
def test_resume_continues_in_the_same_run_directory(interrupted_b, resumed_b):
    result, _ = resumed_b
    assert "Traceback" not in result.stderr, result.describe()
    assert run_dirs(interrupted_b.cwd) == [interrupted_b.run_dir], "the resumed run made a run directory of its own"
    assert f"resumed {interrupted_b.run_dir.relative_to(interrupted_b.cwd)}:" in result.stdout
    assert f"iterations {interrupted_b.completed + 1}..4 " in result.stdout
    iters = [int(m.group(1)) for m in ITER_LINE.finditer(result.stdout)]
    assert iters == list(range(interrupted_b.completed + 1, 5))
    final = torch.load(interrupted_b.run_dir / "final_ckpt.pt", weights_only=True)
    assert (final["iteration"], final["global_step"]) == (4, 400)
    assert not list(interrupted_b.run_dir.glob("*.tmp"))


@pytest.mark.slow
def test_resume_continues_the_optimizer(interrupted_b, resumed_b):
    last = interrupted_b.last_ckpt
    final = torch.load(interrupted_b.run_dir / "final_ckpt.pt", weights_only=True)
    (last_step,), (final_step,) = adam_steps(last), adam_steps(final)
    assert last_step > 0
    # target_kl may stop an update early, so only the direction is certain: the resumed updates add to the count
    assert final_step > last_step, (last_step, final_step)
    assert not torch.equal(final["agent"]["critic.0.weight"], last["agent"]["critic.0.weight"])


@pytest.mark.slow
def test_interrupted_run_matches_the_uninterrupted_one_up_to_the_interruption(run_a, interrupted_b):
    """Same seed, CPU, env workers: B's state after k iterations equals A's (A's ckpt_<k+1>.pt holds k completed
    iterations), and so do the losses and returns B logged until then."""
    k = interrupted_b.completed
    a_ckpt = torch.load(run_a[1] / f"ckpt_{k + 1}.pt", weights_only=True)
    b_ckpt = interrupted_b.last_ckpt
    assert (
        (a_ckpt["iteration"], a_ckpt["global_step"]) == (b_ckpt["iteration"], b_ckpt["global_step"]) == (k, k * BATCH)
    )
    assert_same_tensors(a_ckpt["agent"], b_ckpt["agent"])
    assert adam_steps(a_ckpt) == adam_steps(b_ckpt)
    for i, state in a_ckpt["optimizer"]["state"].items():
        assert_same_tensors(state, b_ckpt["optimizer"]["state"][i])
    a, b = read_scalars(run_a[1]), read_scalars(interrupted_b.run_dir)  # B's: maybe resumed since, after step k * BATCH
    tags = [t for t in a if t.startswith("losses/")] + ["train/return", "eval/return"]
    assert {"losses/value_loss", "losses/policy_loss", "losses/approx_kl"} <= set(tags)
    for tag in tags:
        until = k * BATCH if tag != "eval/return" else k * BATCH - 1  # B may evaluate again at k * BATCH on resume
        a_logged, b_logged = [(s, v) for s, v in a[tag] if s <= until], [(s, v) for s, v in b[tag] if s <= until]
        assert a_logged == b_logged and len(a_logged) >= 2, tag  # exact equality of steps and values


@pytest.mark.slow
def test_checkpoint_holds_the_rng_states(interrupted_b):
    rng = interrupted_b.last_ckpt["rng"]
    assert {"torch", "numpy", "python"} <= set(rng)
    assert isinstance(rng["torch"], torch.Tensor) and rng["torch"].dtype == torch.uint8 and rng["torch"].numel() > 0
    assert rng["numpy"][0] == "MT19937" and rng["numpy"][1].numel() == 624
    assert len(rng["python"][1]) == 625  # random.getstate(): 624 words + the index


def test_resume_restores_the_cuda_rng_states_of_the_gpus_still_visible(monkeypatch):
    import ppo

    calls = []

    def set_rng_state(state, device="cuda"):
        assert device < torch.cuda.device_count(), f"invalid device ordinal {device}"
        calls.append((device, state))

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "set_rng_state", set_rng_state)
    monkeypatch.setattr(torch.cuda.random, "set_rng_state", set_rng_state)  # what set_rng_state_all calls
    state = ppo.rng_state() | dict(
        cuda=[torch.full((16,), 1, dtype=torch.uint8), torch.full((16,), 2, dtype=torch.uint8)]
    )
    ppo.set_rng_state(state)  # saved on 2 GPUs, resumed on 1
    assert [(device, int(s[0])) for device, s in calls] == [(0, 1)]
    assert torch.equal(torch.get_rng_state(), state["torch"])


@pytest.mark.slow
def test_resumed_tensorboard_curves_have_no_duplicate_steps(interrupted_b, resumed_b):
    _, events_before = resumed_b
    files = sorted(interrupted_b.run_dir.glob("events.out.tfevents.*"))
    assert len(files) == len(events_before) + 1 == 2, files  # the resumed run appended one event file
    # the resumed writer purges whatever the interrupted run logged after the checkpoint's step
    assert [step for step, _ in read_scalars(files[-1], raw=True)[SESSION_START]] == [
        interrupted_b.completed * BATCH + 1
    ]
    expected = [BATCH * i for i in range(1, 5)]
    for tag in ("losses/value_loss", "losses/policy_loss", "charts/learning_rate"):
        assert raw_steps(interrupted_b.run_dir, tag) == expected, tag  # even before TensorBoard's purging
        assert [s for s, _ in read_scalars(interrupted_b.run_dir)[tag]] == expected, tag
    eval_steps = [s for s, _ in read_scalars(interrupted_b.run_dir)["eval/success_once"]]
    assert eval_steps == [0, 100, 200, 300, 400]  # before each iteration (--eval-freq 1) and the final one


@pytest.mark.slow
def test_resumed_run_continues_the_lr_and_pull_schedules(run_a, interrupted_b, resumed_b):
    a, b = read_scalars(run_a[1]), read_scalars(interrupted_b.run_dir)
    assert b["charts/learning_rate"] == a["charts/learning_rate"]  # exact: the annealed LR depends only on the step
    assert [v for _, v in a["charts/learning_rate"]] == pytest.approx([3e-4 * (1 - i / 4) for i in range(4)], rel=1e-6)
    assert b["charts/mean_l2_coef"] == a["charts/mean_l2_coef"]  # the pull grows with the step, resumed or not
    assert [v for _, v in a["charts/mean_l2_coef"]] == pytest.approx([0.01 + 0.01 * i for i in range(4)], rel=1e-6)


@pytest.mark.slow
def test_resume_of_a_finished_run_with_a_larger_total_continues_it(extended_then_sigterm, run_a):
    stopped = extended_then_sigterm
    out = stopped.result.stdout
    assert f"resumed {stopped.run_dir.relative_to(stopped.cwd)}:" in out
    assert "iterations 5..1000 " in out
    iters = [int(m.group(1)) for m in ITER_LINE.finditer(out)]
    assert iters[0] == 5 and iters == list(range(5, stopped.completed + 1))
    assert [m.group(3) for m in ITER_LINE.finditer(out)][0] == "500"
    assert run_dirs(stopped.cwd) == [stopped.run_dir]
    assert stopped.last_ckpt["args"]["total_timesteps"] == 100000
    (a_step,) = adam_steps(torch.load(run_a[1] / "final_ckpt.pt", weights_only=True))
    (step,) = adam_steps(stopped.last_ckpt)
    assert step > a_step
    value_loss = [s for s, _ in read_scalars(stopped.run_dir)["losses/value_loss"]]
    assert value_loss == [BATCH * i for i in range(1, stopped.completed + 1)]
    assert raw_steps(stopped.run_dir, "losses/value_loss") == value_loss


@pytest.mark.slow
def test_resume_of_a_finished_run_logs_each_eval_step_once(extended_then_sigterm):
    # final_ckpt.pt was written right after the evaluation at step 400, so the resumed run does not repeat it, and
    # evaluates again at every iteration after (--eval-freq 1): at least at step 500, iteration 6's start
    stopped = extended_then_sigterm
    steps = [s for s, _ in read_scalars(stopped.run_dir)["eval/success_once"]]
    assert steps[:6] == [0, 100, 200, 300, 400, 500], f"eval steps: {steps}"
    assert steps == [BATCH * i for i in range(len(steps))], f"eval steps: {steps}"
    assert (stopped.run_dir / "ckpt_6.pt").exists()


# --------------------------------------------------------------------------- resume with another batch size
@pytest.fixture(scope="module", params=[4, 1], ids=["larger_batch", "smaller_batch"])
def resized(request, tmp_path_factory, run_a):
    """A copy of the finished A (4 iterations of 100 steps) resumed with --num-envs 4 (batches of 200) to 1000 steps,
    or with --num-envs 1 (batches of 50) to 500 steps."""
    num_envs = request.param
    total = 1000 if num_envs == 4 else 500
    cwd = tmp_path_factory.mktemp(f"resized_{num_envs}")
    run_dir = copy_run(run_a[1], cwd)
    before = {p.name: p.read_bytes() for p in run_dir.glob("ckpt_*.pt")}
    result = run_ppo(
        ["--resume", f"runs/{run_dir.name}/final_ckpt.pt", "--num-envs", num_envs, "--total-timesteps", total],
        cwd,
        timeout=240,
    )
    assert result.returncode == 0, result.describe()
    return SimpleNamespace(result=result, run_dir=run_dir, before=before, batch=50 * num_envs, total=total)


@pytest.mark.slow
def test_resume_with_another_batch_size_trains_to_the_total_as_a_fresh_run_would(resized):
    lines = [m.groups() for m in ITER_LINE.finditer(resized.result.stdout)]
    steps = list(range(400 + resized.batch, resized.total + 1, resized.batch))
    last = 4 + len(steps)
    assert lines == [(str(i), str(last), str(s)) for i, s in zip(range(5, last + 1), steps, strict=True)], (
        resized.result.stdout
    )
    assert "Traceback" not in resized.result.stderr
    final = torch.load(resized.run_dir / "final_ckpt.pt", weights_only=True)
    assert final["global_step"] == resized.total and final["iteration"] == last
    # --anneal-lr: what a fresh run of this total has at each iteration's first step
    scalars = read_scalars(resized.run_dir)
    lr = scalars["charts/learning_rate"][4:]
    assert [s for s, _ in lr] == steps
    assert [v for _, v in lr] == pytest.approx([3e-4 * (1 - (s - resized.batch) / resized.total) for s in steps])
    pull = scalars["charts/mean_l2_coef"][4:]
    assert [v for _, v in pull] == pytest.approx([0.01 + 100 * (s - resized.batch) / 1e6 for s in steps])
    for line in resized.result.stdout.splitlines():
        if line.startswith("iter "):
            assert re.search(r"ETA 0:00:\d\d$", line), line  # a minute at most: a few iterations of seconds


@pytest.mark.slow
def test_resume_with_another_batch_size_writes_new_checkpoints_only(resized):
    names = {p.name for p in resized.run_dir.glob("ckpt_*.pt")}
    last = 4 + (resized.total - 400) // resized.batch
    assert names == set(resized.before) | {f"ckpt_{i}.pt" for i in range(6, last + 1)}  # --eval-freq 1
    for name, data in resized.before.items():
        assert (resized.run_dir / name).read_bytes() == data, f"{name} was overwritten"
    for i in range(6, last + 1):
        assert torch.load(resized.run_dir / f"ckpt_{i}.pt", weights_only=True)["iteration"] == i - 1


# ------------------------------------------------------------------------------------------------- atomic writes
@pytest.mark.slow
def test_no_tmp_files_remain(run_a, interrupted_b, resumed_b, extended_then_sigterm):
    for run_dir in (run_a[1], interrupted_b.run_dir, extended_then_sigterm.run_dir):
        assert list(run_dir.glob("*.pt")), run_dir
        assert not list(run_dir.rglob("*.tmp")), run_dir
