"""Args: the backend presets and the command-line flags that override them (resolve_args, flags_given)."""

from dataclasses import asdict

import pytest

import ppo


def test_gpu_keeps_upstream_defaults():
    args, backend = ppo.resolve_args(ppo.Args(env_id="PullCube-v1"), cuda_available=True)  # a task with no entry
    assert backend == "gpu"
    assert (args.num_envs, args.num_steps, args.num_minibatches, args.update_epochs) == (512, 50, 32, 4)
    assert args.mean_l2_coef == 0.0
    assert args.capture_video is True
    assert args.batch_size == 512 * 50 and args.minibatch_size == 512 * 50 // 32


def test_cpu_preset_applies_where_no_flag_was_given():
    args, backend = ppo.resolve_args(ppo.Args(), cuda_available=False)
    assert backend == "cpu"
    assert args.num_envs == ppo.cpu_default_num_envs(args.num_eval_envs)
    assert (args.num_steps, args.num_minibatches, args.update_epochs, args.mean_l2_coef) == (100, 4, 8, 0.01)
    assert args.capture_video is False, "lavapipe video is off by default on CPU"


def test_cpu_preset_never_overrides_a_given_flag():
    cli = ppo.Args(num_envs=3, num_steps=40, num_minibatches=3, update_epochs=2, capture_video=True, mean_l2_coef=0.0)
    args, _ = ppo.resolve_args(cli, cuda_available=False, given=frozenset({"capture_video"}))
    assert (args.num_envs, args.num_steps, args.num_minibatches, args.update_epochs) == (3, 40, 3, 2)
    assert args.mean_l2_coef == 0.0
    assert args.capture_video is True


def test_gpu_takes_upstreams_values_for_a_task_it_lists(capsys):
    args, _ = ppo.resolve_args(ppo.Args(env_id="PushT-v1"), cuda_available=True)  # examples.sh, baselines.sh's scale
    upstream = (args.num_envs, args.update_epochs, args.num_steps, args.gamma, args.reward_scale)
    assert upstream == (1024, 8, 100, 0.99, 0.1)
    assert args.num_minibatches == 32, "the preset fills what the task leaves"
    assert "; PushT-v1's own: num_envs=1024, update_epochs=8, num_steps=100, gamma=0.99" in capsys.readouterr().out


def test_a_flag_beats_the_tasks_value_which_beats_the_preset_which_beats_the_default(monkeypatch, capsys):
    own = dict(num_steps=40, gamma=0.95, update_epochs=2)
    monkeypatch.setitem(ppo.TASK_SETTINGS, "PushCube-v1", dict(ppo.TASK_SETTINGS["PushCube-v1"], cpu=own))
    cli = ppo.Args(env_id="PushCube-v1", update_epochs=3)
    args, _ = ppo.resolve_args(cli, cuda_available=False, given=frozenset({"update_epochs"}))
    assert (args.update_epochs, args.num_steps, args.gamma) == (3, 40, 0.95), "flag, then the task's values"
    assert (args.num_minibatches, args.gae_lambda) == (4, 0.9), "then the CPU preset, then the default"
    line = capsys.readouterr().out.strip()
    assert line.startswith("CPU simulation preset: num_minibatches=4, mean_l2_coef=0.01"), line
    assert line.endswith("; PushCube-v1's own: num_steps=40, gamma=0.95"), line
    args, _ = ppo.resolve_args(ppo.Args(env_id="PushCube-v1"), cuda_available=True)
    assert (args.num_steps, args.gamma) == (20, 0.8), "the CPU entry stays off GPU simulation"


def test_a_flag_of_none_wins_where_none_is_not_the_default():
    args, _, _ = ppo.parse_command_line(["--control-mode", "None", "--target-kl", "None", "--num-steps", "None"])
    assert (args.control_mode, args.target_kl) == (None, None), "the task's own controller; no KL stop"
    assert args.num_steps == 100, "None is num_steps' default: the preset's value"


# ------------------------------------------------------------------------------------------------------ on --resume
def checkpoint_of(**args) -> dict:
    """A checkpoint of a run that trained 400 of its 1,000 steps with these args (the rest Args' defaults)."""
    saved = ppo.Args(
        total_timesteps=1000, num_envs=2, num_steps=50, num_minibatches=2, update_epochs=1, mean_l2_coef=0.01, **args
    )
    return dict(args=asdict(saved), iteration=4, global_step=400)


def test_on_resume_a_flag_beats_the_checkpoint_which_beats_the_task_which_beats_the_preset(monkeypatch, capsys):
    monkeypatch.setitem(ppo.TASK_SETTINGS, "PushCube-v1", dict(cpu=dict(gamma=0.95, num_steps=40)))
    ckpt = checkpoint_of(env_id="PushCube-v1", gamma=0.9, seed=5)
    del ckpt["args"]["num_steps"], ckpt["args"]["update_epochs"]  # fields the run's ppo.py did not have yet
    cli = ppo.Args(resume="runs/x/final_ckpt.pt", seed=1)
    args, _ = ppo.resolve_args(cli, cuda_available=False, given=frozenset({"resume", "seed"}), ckpt=ckpt)
    assert args.seed == 1, "the flag"
    assert (args.gamma, args.num_envs, args.total_timesteps) == (0.9, 2, 1000), "the checkpoint, over the task"
    assert args.num_steps == 40, "the task, where the checkpoint has no value"
    assert args.update_epochs == 8, "the preset, where neither has one"
    lines = capsys.readouterr().out.splitlines()
    assert lines == [
        "CPU simulation preset: update_epochs=8; PushCube-v1's own: num_steps=40",
        "resumed with the args of runs/x/final_ckpt.pt, and from the command line seed=1",
    ], lines


def test_resume_overrides_with_every_flag_given_even_at_its_default_value(capsys):
    ckpt = checkpoint_of(anneal_lr=True, seed=5)
    argv = ["--resume", "runs/x/final_ckpt.pt", "--total-timesteps", "10000000", "--no-anneal-lr", "--seed=1"]
    cli = ppo.Args(resume="runs/x/final_ckpt.pt", total_timesteps=10_000_000, anneal_lr=False, seed=1)
    assert ppo.flags_given(argv) == {"resume", "total_timesteps", "anneal_lr", "seed"}
    args, _ = ppo.resolve_args(cli, cuda_available=False, given=frozenset(ppo.flags_given(argv)), ckpt=ckpt)
    assert (args.total_timesteps, args.anneal_lr, args.seed) == (10_000_000, False, 1)
    assert args.num_envs == 2, "a flag not given keeps the checkpoint's value"
    assert args.resume == "runs/x/final_ckpt.pt" and args.checkpoint is None
    assert args.num_iterations == 4 + (10_000_000 - 400) // 100, "the resumed run goes on from the checkpoint's step"
    out = capsys.readouterr().out
    assert "simulation preset" not in out, "every value came from the checkpoint or a flag"
    assert "and from the command line seed=1, total_timesteps=10000000, anneal_lr=False" in out


def test_resume_keeps_a_none_the_run_trained_with():
    ckpt = checkpoint_of(target_kl=None, control_mode=None)
    cli = ppo.Args(resume="runs/x/final_ckpt.pt")
    args, _ = ppo.resolve_args(cli, cuda_available=False, given=frozenset({"resume"}), ckpt=ckpt)
    assert (args.target_kl, args.control_mode) == (None, None)


def test_resuming_a_checkpoint_from_before_the_mean_l2_penalty_keeps_it_off():
    ckpt = checkpoint_of()
    del ckpt["args"]["mean_l2_coef"]  # as written by ppo.py before the flag existed
    cli = ppo.Args(resume="runs/x/final_ckpt.pt")
    args, _ = ppo.resolve_args(cli, cuda_available=False, given=frozenset({"resume"}), ckpt=ckpt)
    assert args.mean_l2_coef == 0.0, "the CPU preset's penalty would change the resumed run's loss"


# ----------------------------------------------------------------------------------------------------------- others
def test_cpu_default_num_envs_is_bounded():
    n = ppo.cpu_default_num_envs(num_eval_envs=8)
    assert 1 <= n <= 64


def test_flags_given_reads_every_spelling():
    argv = ["--num-envs", "4", "--num_steps=10", "--no-capture-video", "--seed", "1", "--bogus", "x"]
    assert ppo.flags_given(argv) == {"num_envs", "num_steps", "capture_video", "seed"}


# ManiSkillVectorEnv asserts that GPU envs with partial resets are never reconfigured (one scene holds them all);
# PickCube-v1 on GPU: examples.sh's 1024 envs
GPU_REFUSED = {
    "training": (dict(reconfiguration_freq=5), "--reconfiguration-freq 5 with --partial-reset over 1024 envs"),
    "eval": (dict(eval_partial_reset=True), "--eval-reconfiguration-freq 1 with --eval-partial-reset over 8 envs"),
}


@pytest.mark.parametrize("case", list(GPU_REFUSED))
def test_gpu_refuses_reconfiguring_envs_with_partial_resets(case, capsys):
    overrides, message = GPU_REFUSED[case]
    with pytest.raises(SystemExit) as exit_info:
        ppo.resolve_args(ppo.Args(**overrides), cuda_available=True)
    assert exit_info.value.code == 1
    error = capsys.readouterr().err
    assert error.startswith(f"error: {message}") and error.count("\n") == 1, error
    assert "--sim-backend cpu" in error


@pytest.mark.parametrize(
    "overrides",
    [
        dict(reconfiguration_freq=5, partial_reset=False),  # no partial resets
        dict(reconfiguration_freq=0),  # never reconfigured
        dict(reconfiguration_freq=5, num_envs=1, num_minibatches=1),  # one env may be
        dict(eval_partial_reset=True, eval_reconfiguration_freq=0),
        dict(eval_partial_reset=True, num_eval_envs=1),
    ],
)
def test_gpu_accepts_what_maniskill_accepts(overrides):
    _, backend = ppo.resolve_args(ppo.Args(**overrides), cuda_available=True)
    assert backend == "gpu"


@pytest.mark.parametrize("overrides", [dict(reconfiguration_freq=5), dict(eval_partial_reset=True)])
def test_cpu_accepts_reconfiguring_envs_with_partial_resets(overrides):
    _, backend = ppo.resolve_args(ppo.Args(**overrides), cuda_available=False)  # one ManiSkill scene per CPU env
    assert backend == "cpu"
    _, backend = ppo.resolve_args(ppo.Args(sim_backend="cpu", **overrides), cuda_available=True)
    assert backend == "cpu"


def test_evaluate_on_gpu_checks_only_the_eval_envs():
    args, _ = ppo.resolve_args(ppo.Args(evaluate=True, checkpoint="x.pt", reconfiguration_freq=5), cuda_available=True)
    assert args.evaluate


def torchrun_rank(monkeypatch, rank: int, local_world: int, world: int):
    """This process as rank `rank` of a torchrun job of `world` ranks, `local_world` of them on this node."""
    environ = dict(
        RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank % local_world), LOCAL_WORLD_SIZE=str(local_world)
    )
    monkeypatch.setattr(ppo, "RANKS", ppo.Ranks(environ))


@pytest.mark.parametrize("rank", [0, 1])
def test_more_ranks_on_a_node_than_gpus_is_refused_on_every_rank(monkeypatch, capsys, rank):
    import torch

    torchrun_rank(monkeypatch, rank, local_world=2, world=2)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(SystemExit) as exit_:
        ppo.resolve_args(ppo.Args(sim_backend="cpu", num_envs=4), cuda_available=True)
    assert exit_.value.code == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [
        f"error: rank {rank}: this node has 1 GPU(s) for the 2 ranks torchrun started on it; pass "
        "--nproc-per-node at most 1, or --no-cuda to train on CPU"
    ]


@pytest.mark.parametrize("cuda, gpus", [(True, 2), (False, 1)])
def test_as_many_ranks_as_gpus_or_no_cuda_is_accepted(monkeypatch, cuda, gpus):
    import torch

    torchrun_rank(monkeypatch, 1, local_world=2, world=4)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: gpus)
    _, backend = ppo.resolve_args(ppo.Args(sim_backend="cpu", num_envs=4, cuda=cuda), cuda_available=True)
    assert backend == "cpu"
