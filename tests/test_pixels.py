"""Training from pixels (--obs-mode rgb/rgbd/depth): the packed observation, the encoder and heads as upstream's
ppo_rgb.py, the refusals, and a tiny camera's run through CPU env workers, checkpoints, --evaluate and --resume."""

import json
import math
import os
import shlex
import signal
import subprocess
import sys
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn
from conftest import (
    PPO_PATH,
    assert_clean_stop,
    assert_no_survivors,
    assert_user_error,
    num_worker_processes,
    run_ppo,
    single_run_dir,
    stopped_run,
)

import ppo

CAMERA = 36  # the smallest image NatureCNN takes: the fastest to render
PARTS = gym.spaces.Dict(
    state=gym.spaces.Box(-np.inf, np.inf, (5,), np.float32),
    rgb=gym.spaces.Box(0, 255, (CAMERA, CAMERA, 6), np.uint8),  # two cameras' channels, as FlattenRGBD stacks them
    depth=gym.spaces.Box(-(2**15), 2**15 - 1, (CAMERA, CAMERA, 2), np.int16),
)


class FakePixelEnv(gym.Env):
    """What FlattenRGBDObservationWrapper leaves: a dict of batched tensors, and the base env's space for them."""

    def __init__(self, parts=PARTS, num_envs=3):
        self.single_observation_space, self.num_envs = parts, num_envs
        self.observation_space = parts
        self.action_space = gym.spaces.Box(-1, 1, (4,), np.float32)


def sample(parts=PARTS, n=3, seed=0) -> dict:
    rng = np.random.default_rng(seed)
    out = {}
    for k, space in parts.items():
        if space.dtype == np.float32:
            out[k] = torch.from_numpy(rng.standard_normal((n, *space.shape), dtype=np.float32))
        else:
            out[k] = torch.from_numpy(rng.integers(0, 200, (n, *space.shape)).astype(space.dtype))
    return out


def pixel_envs(parts=PARTS):
    packed = ppo.PackedObservation(FakePixelEnv(parts))
    return packed, gym.spaces.Box(-1, 1, (4,), np.float32)


def test_packed_observation_unpacks_to_the_same_parts():
    packed, _ = pixel_envs()
    obs = sample()
    row = packed.observation(obs)
    assert row.dtype == torch.uint8 and row.shape == (3, packed.single_observation_space.shape[0])
    assert packed.single_observation_space.shape[0] == 5 * 4 + CAMERA * CAMERA * (6 + 2 * 2)
    encoder = ppo.PixelEncoder(packed.packed_parts)
    assert list(encoder.layout) == ["state", "rgb", "depth"]
    for k, v in obs.items():
        part = encoder.part(row, k)
        assert part.dtype == v.dtype and torch.equal(part, v)


def agent_for(parts, norm_obs=False):
    packed, action_space = pixel_envs(parts)
    envs = SimpleNamespace(
        single_observation_space=packed.single_observation_space,
        single_action_space=action_space,
        obs_parts=packed.packed_parts,
    )
    torch.manual_seed(0)
    return ppo.Agent(envs, norm_obs), packed


def test_encoder_is_nature_cnn_with_a_state_layer_and_upstreams_heads():
    agent, _ = agent_for(PARTS)
    convs = [m for m in agent.encoder.cnn if isinstance(m, nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (8, 32, (8, 8), (4, 4)),  # 6 rgb channels of two cameras and their 2 depth channels
        (32, 64, (4, 4), (2, 2)),
        (64, 64, (3, 3), (1, 1)),
    ]
    fc = [m for m in agent.encoder.cnn if isinstance(m, nn.Linear)]
    assert [(f.in_features, f.out_features) for f in fc] == [(64, 256)]  # 36 px leave 1x1x64
    assert (agent.encoder.state.in_features, agent.encoder.state.out_features) == (5, 256)
    for net, out_dim in ((agent.critic, 1), (agent.actor_mean, 4)):
        linears = [m for m in net if isinstance(m, nn.Linear)]
        assert [(m.in_features, m.out_features) for m in linears] == [(512, 512), (512, out_dim)]
        assert all(torch.count_nonzero(m.bias) == 0 for m in linears)
    out = dict(critic=2**0.5, actor_mean=0.01 * 2**0.5)  # upstream's gains; the state path keeps 1.0 for the critic
    for name, gain in out.items():
        weight = getattr(agent, name)[-1].weight.detach().double()
        assert torch.allclose(weight @ weight.T, gain**2 * torch.eye(weight.shape[0], dtype=torch.float64), atol=1e-6)


def test_without_state_the_heads_read_the_images_alone():
    parts = gym.spaces.Dict(rgb=PARTS["rgb"])
    agent, packed = agent_for(parts)
    assert agent.encoder.state is None and agent.encoder.out_features == 256
    assert agent.critic[0].in_features == 256
    value = agent.get_value(packed.observation(sample(parts)))
    assert value.shape == (3, 1) and torch.isfinite(value).all()


def test_norm_obs_normalises_the_state_part_only():
    agent, packed = agent_for(PARTS, norm_obs=True)
    assert agent.obs_norm.mean.shape == (5,)
    obs = packed.observation(sample())
    agent.obs_norm.update(agent.state_of(obs))
    assert agent.obs_norm.count == 3
    assert torch.allclose(agent.obs_norm.mean, sample()["state"].mean(0))


def test_images_scale_to_unit_range_and_depth_to_metres():
    agent, packed = agent_for(PARTS)
    seen = {}
    agent.encoder.cnn[0].register_forward_hook(lambda m, inputs, out: seen.update(x=inputs[0]))
    obs = sample()
    agent.get_value(packed.observation(obs))
    images = seen["x"].permute(0, 2, 3, 1)
    assert torch.allclose(images[..., :6], obs["rgb"].float() / 255)
    assert torch.allclose(images[..., 6:], obs["depth"].float() / 1000)


# ------------------------------------------------------------------------------------------------------- flags
UPSTREAM_RGB = [  # ppo_rgb.py's commands in upstream's examples.sh, spelled as there
    '--env_id="PushCube-v1" --num_envs=256 --update_epochs=8 --num_minibatches=8 --total_timesteps=1_000_000 '
    "--eval_freq=10 --num-steps=20",
    '--env_id="PickCube-v1" --num_envs=256 --update_epochs=8 --num_minibatches=8 --total_timesteps=10_000_000',
    '--env_id="AnymalC-Reach-v1" --num_envs=256 --update_epochs=8 --num_minibatches=32 --total_timesteps=10_000_000 '
    "--num-steps=200 --num-eval-steps=200 --gamma=0.99 --gae_lambda=0.95",
    '--env_id="MS-AntWalk-v1" --num_envs=256 --update_epochs=8 --num_minibatches=32 --total_timesteps=5_000_000 '
    '--eval_freq=15 --num_eval_steps=1000 --num_steps=200 --gamma=0.97 --no-include-state --render_mode="rgb_array" '
    "--ent_coef=1e-3",
]


@pytest.mark.parametrize("command", UPSTREAM_RGB, ids=lambda c: c.split('"')[1])
def test_upstreams_ppo_rgb_commands_parse_with_obs_mode_rgb(command):
    import tyro

    argv = shlex.split(command) + ["--obs-mode", "rgb"]
    cli = tyro.cli(ppo.Args, args=argv)
    args, backend = ppo.resolve_args(cli, cuda_available=True, given=frozenset(ppo.flags_given(argv)))
    assert backend == "gpu" and args.obs_mode == "rgb"
    assert args.include_state == ("--no-include-state" not in argv)
    for name, value in (token[2:].split("=") for token in argv if "=" in token):
        got = getattr(args, name.replace("-", "_"))
        assert got == type(got)(value), (name, got, value)


# ------------------------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "extra, words",
    [
        (["--obs-mode", "pointcloud"], ["--obs-mode pointcloud is not supported", "state, rgb, rgbd or depth"]),
        (["--camera-size", "64"], ["--camera-size", "--obs-mode rgb"]),
        (["--obs-mode", "rgb", "--camera-size", "32"], ["--camera-size must be at least 36", "got 32"]),
        (["--obs-mode", "rgb", "--no-include-state", "--norm-obs"], ["--norm-obs", "--no-include-state"]),
    ],
)
def test_pixel_flags_that_cannot_work_are_refused_before_any_env(tmp_path, extra, words):
    result = run_ppo(["--env-id", "PushCube-v1", "--sim-backend", "cpu", *extra], tmp_path, timeout=60)
    assert_user_error(result, *words)
    assert not (tmp_path / "runs").exists()


def test_an_unknown_obs_mode_gets_tyros_choice_error(tmp_path):
    result = run_ppo(["--obs-mode", "sepia"], tmp_path, timeout=60)
    assert result.returncode == 2, result.describe()
    assert "sepia" in result.stderr and "rgbd" in result.stderr and "Traceback" not in result.stderr


# ------------------------------------------------------------------------------------------------ a tiny camera's run
RGB = (
    f"--env-id PushCube-v1 --sim-backend cpu --obs-mode rgb --camera-size {CAMERA} --num-envs 2 --env-workers 2 "
    "--num-steps 20 --num-minibatches 2 --update-epochs 1 --num-eval-envs 2 --eval-freq 1 --total-timesteps 80 "
    "--no-capture-video --seed 2"
).split()


@pytest.fixture(scope="module")
def rgb_run(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("rgb_run")
    result = run_ppo(RGB + ["--exp-name", "rgb"], cwd, timeout=400)
    assert result.returncode == 0, result.describe()
    return cwd, result


@pytest.mark.slow
def test_rgb_trains_in_env_workers_and_checkpoints_its_observations(rgb_run):
    cwd, result = rgb_run
    assert "iter 2/2" in result.stdout
    ckpt = torch.load(cwd / "runs/rgb/final_ckpt.pt", weights_only=True)
    assert {k: ckpt["args"][k] for k in ppo.OBSERVATION_ARGS} == dict(
        obs_mode="rgb", include_state=True, camera_size=CAMERA
    )
    assert any(k.startswith("encoder.cnn.") for k in ckpt["agent"])
    assert ckpt["obs_shape"][0] > CAMERA * CAMERA * 3  # the image's bytes, then the state's


EVALUATE_RGB = "--evaluate --checkpoint runs/rgb/final_ckpt.pt --env-id PushCube-v1 --sim-backend cpu".split()


@pytest.mark.slow
def test_evaluate_takes_the_observation_mode_from_the_checkpoint(rgb_run):
    cwd, _ = rgb_run
    result = run_ppo(EVALUATE_RGB + ["--num-eval-envs", "2", "--no-save-trajectory"], cwd, timeout=300)
    assert result.returncode == 0, result.describe()
    metrics = json.loads((cwd / "runs/rgb/final_ckpt.eval.json").read_text())
    assert metrics["num_episodes"] == 2 and not math.isnan(metrics["success_once"])


@pytest.mark.slow
@pytest.mark.parametrize(
    "command",
    [
        ["--evaluate", "--checkpoint", "runs/rgb/final_ckpt.pt", "--obs-mode", "state"],
        ["--resume", "runs/rgb/final_ckpt.pt", "--total-timesteps", "200", "--obs-mode", "depth"],
        ["--resume", "runs/rgb/final_ckpt.pt", "--total-timesteps", "200", "--camera-size", "48"],
    ],
)
def test_a_contradicting_observation_flag_is_refused_in_one_line(rgb_run, command):
    cwd, _ = rgb_run
    result = run_ppo(command, cwd, timeout=60)
    assert_user_error(result, "contradicts runs/rgb/final_ckpt.pt", "drop the flag")


@pytest.mark.slow
def test_rgbd_in_one_process_without_state(tmp_path):
    """One env: ManiSkillVectorEnv in the trainer, as on GPU; depth and rgb stacked, no state beside them."""
    args = (
        f"--env-id PushCube-v1 --sim-backend cpu --obs-mode rgbd --no-include-state --camera-size {CAMERA} "
        "--num-envs 1 --num-eval-envs 1 --num-steps 20 --num-minibatches 1 --update-epochs 1 --total-timesteps 40 "
        "--no-capture-video"
    ).split()
    result = run_ppo(args, tmp_path, timeout=300)
    assert result.returncode == 0, result.describe()
    ckpt = torch.load(single_run_dir(tmp_path) / "final_ckpt.pt", weights_only=True)
    assert ckpt["agent"]["encoder.cnn.0.weight"].shape[1] == 4  # 3 rgb channels and 1 depth
    assert "encoder.state.weight" not in ckpt["agent"]


@pytest.fixture(scope="module")
def no_camera_task() -> str:
    """PushCube-v1 without its camera, registered in this process."""
    from mani_skill.envs.tasks.tabletop.push_cube import PushCubeEnv
    from mani_skill.utils.registration import register_env

    @register_env("NoCameraPushCube-v1", max_episode_steps=50)
    class NoCameraPushCube(PushCubeEnv):
        @property
        def _default_sensor_configs(self):
            return []

    return "NoCameraPushCube-v1"


def test_a_task_without_a_camera_is_refused_in_one_line(no_camera_task, capsys):
    cli = ppo.Args(env_id=no_camera_task, sim_backend="cpu", obs_mode="rgb", num_envs=1, num_minibatches=1)
    args, backend = ppo.resolve_args(cli, cuda_available=False)
    with pytest.raises(SystemExit) as stop:
        ppo.make_envs(args, backend, 1, torch.device("cpu"), for_eval=False)
    assert stop.value.code == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line == f"error: {no_camera_task} has no camera: --obs-mode rgb needs one; train it with --obs-mode state"


def test_a_task_entrys_norm_obs_yields_to_no_include_state():
    """PokeCube-v1's CPU entry normalises the state; from images alone there is none to normalise."""
    args, _ = ppo.resolve_args(ppo.Args(env_id="PokeCube-v1", obs_mode="rgb"), cuda_available=False)
    assert args.norm_obs is True
    args, _ = ppo.resolve_args(
        ppo.Args(env_id="PokeCube-v1", obs_mode="rgb", include_state=False), cuda_available=False
    )
    assert args.norm_obs is False


@pytest.mark.slow
def test_rgb_evaluation_records_a_video_and_a_trajectory(rgb_run):
    cwd, _ = rgb_run
    result = run_ppo(EVALUATE_RGB + ["--num-eval-envs", "1", "--capture-video"], cwd, timeout=300)
    assert result.returncode == 0, result.describe()
    test_videos = cwd / "runs/rgb/test_videos"
    assert (test_videos / "trajectory.h5").is_file() and list(test_videos.glob("*.mp4")), result.describe()


@pytest.mark.slow
def test_rgb_under_torchrun_with_two_ranks(tmp_path):
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", str(PPO_PATH)]
    args = RGB + ["--num-envs", "4", "--total-timesteps", "160", "--exp-name", "ddp"]  # the later flags win
    proc = subprocess.run(
        [*torchrun, *args], cwd=tmp_path, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=400
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ckpt = torch.load(tmp_path / "runs/ddp/final_ckpt.pt", weights_only=True)
    assert ckpt["ranks"] == 2 and ckpt["global_step"] == 160 and ckpt["args"]["obs_mode"] == "rgb"


RGB_LONG = RGB + ["--num-eval-envs", "1", "--total-timesteps", "100000", "--eval-freq", "1000"]  # 2 workers, no more


def signalled_rgb_run(cwd, action):
    def act(live):
        live.wait_for("iter 2/", timeout=300)
        workers = num_worker_processes(live)
        action(live, workers)
        return len(workers)

    return stopped_run(cwd, RGB_LONG, act, timeout=120)


@pytest.mark.slow
def test_an_rgb_run_stops_on_ctrl_c_with_its_checkpoint(tmp_path):
    stopped = signalled_rgb_run(tmp_path, lambda live, _: os.killpg(live.proc.pid, signal.SIGINT))
    assert_clean_stop(stopped, 130, "stopped by SIGINT")
    assert_no_survivors(stopped)
    assert stopped.last_ckpt["args"]["obs_mode"] == "rgb" and stopped.last_ckpt["iteration"] == stopped.completed


@pytest.mark.slow
def test_a_killed_rgb_env_worker_stops_the_run_with_its_checkpoint(tmp_path):
    stopped = signalled_rgb_run(tmp_path, lambda _, workers: workers[1].kill())
    assert_clean_stop(stopped, 1, "CPU env worker 1", "died with exit code -9")
    assert_no_survivors(stopped)


def test_pixel_presets_are_ppo_rgbs_on_gpu_and_the_measured_ones_on_cpu(capsys):
    args, _ = ppo.resolve_args(ppo.Args(env_id="PushCube-v1", obs_mode="rgb"), cuda_available=True)
    assert (args.num_envs, args.num_steps, args.num_minibatches, args.update_epochs) == (256, 20, 8, 8)  # not 2048
    assert args.camera_size is None  # the task's own
    assert (
        capsys.readouterr()
        .out.splitlines()[-1]
        .endswith("; from pixels: num_envs=256, num_steps=20, num_minibatches=8, update_epochs=8, target_kl=0.2")
    )
    args, _ = ppo.resolve_args(ppo.Args(env_id="PullCube-v1", obs_mode="rgb"), cuda_available=False)
    assert args.camera_size == 64 and (args.num_steps, args.num_minibatches, args.update_epochs) == (100, 8, 8)
    assert args.eval_freq == 10
    assert (
        capsys.readouterr()
        .out.splitlines()[-1]
        .endswith("; from pixels: camera_size=64, num_minibatches=8, eval_freq=10")
    )
    args, _ = ppo.resolve_args(ppo.Args(env_id="PullCube-v1"), cuda_available=False)
    assert args.camera_size is None


def test_evaluate_keeps_a_checkpoints_camera_size_of_none_the_tasks_own():
    ckpt = dict(args=dict(obs_mode="rgb", include_state=True, camera_size=None))  # trained on GPU, at 128 px
    cli = ppo.Args(evaluate=True, checkpoint="x.pt")
    args, _ = ppo.resolve_args(cli, cuda_available=False, given=frozenset({"evaluate", "checkpoint"}), ckpt=ckpt)
    assert args.obs_mode == "rgb" and args.camera_size is None, "not the CPU preset's 64: the policy's input size"
