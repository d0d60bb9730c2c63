"""Real ManiSkill CPU runs of PushCube-v1 (50-step horizon): training, TensorBoard, checkpoints, evaluation, videos.

The runs themselves are session fixtures in conftest.py (shared with test_bad_input.py): 2 iterations, --eval-freq 1.
"""

import json
import math

import pytest
import torch
from conftest import MULTI, _train, assert_user_error, read_scalars, run_ppo

pytestmark = pytest.mark.slow  # every test looks at a real training run

REQUIRED_TAGS = (
    "eval/success_once eval/return losses/value_loss losses/policy_loss losses/approx_kl charts/SPS train/return"
).split()
CKPT_KEYS = {"agent", "optimizer", "args", "global_step", "iteration", "obs_shape", "act_shape"}


@pytest.fixture(params=["multi", "single"])
def trained(request):
    return request.getfixturevalue("trained_multi" if request.param == "multi" else "trained_single_video")


def test_training_exits_cleanly(trained):
    assert trained.result.returncode == 0
    assert "Traceback" not in trained.result.stderr
    assert "done:" in trained.result.stdout


def test_tensorboard_holds_the_metrics(trained):
    scalars = read_scalars(trained.run_dir)
    missing = [t for t in REQUIRED_TAGS if t not in scalars]
    assert not missing, f"missing tags {missing}; have {sorted(scalars)}"
    num_envs = int(trained.args[trained.args.index("--num-envs") + 1])
    batch = num_envs * 50
    # 2 iterations -> losses/charts/train at steps batch, 2*batch; eval at iterations 1, 2 and after the last
    for tag in ("losses/value_loss", "losses/policy_loss", "losses/approx_kl", "charts/SPS", "train/return"):
        assert [s for s, _ in scalars[tag]] == [batch, 2 * batch], tag
    assert [s for s, _ in scalars["eval/success_once"]] == [0, batch, 2 * batch]
    for tag in REQUIRED_TAGS:
        assert all(math.isfinite(v) for _, v in scalars[tag]), tag
    assert all(0.0 <= v <= 1.0 for _, v in scalars["eval/success_once"])
    assert all(v > 0 for _, v in scalars["charts/SPS"])
    assert all(v >= 0 for _, v in scalars["losses/value_loss"])
    # every eval and training episode of PushCube lasts its full 50-step horizon unless it succeeds earlier
    assert all(0 < v <= 50 for _, v in scalars["eval/episode_len"])


def test_time_tags_are_upstreams_and_add_up(trained):
    """Upstream's time/ tags, under its names: each iteration's rollout and update seconds, the rollout's steps per
    second, and their running totals; each evaluation's seconds."""
    scalars = read_scalars(trained.run_dir)
    batch = int(trained.args[trained.args.index("--num-envs") + 1]) * 50
    every = ["step", "rollout_time", "update_time", "rollout_fps", "total_rollout_time", "total_update_time"]
    for tag in every + ["total_rollout+update_time"]:
        assert [s for s, _ in scalars[f"time/{tag}"]] == [batch, 2 * batch], tag
    time = {tag: [v for _, v in scalars[f"time/{tag}"]] for tag in every + ["total_rollout+update_time"]}
    assert time["step"] == [batch, 2 * batch]
    assert all(t > 0 for t in time["rollout_time"] + time["update_time"])
    assert time["rollout_fps"] == pytest.approx([batch / t for t in time["rollout_time"]], rel=1e-5)
    for k in ("rollout_time", "update_time"):
        assert time[f"total_{k}"] == pytest.approx([time[k][0], time[k][0] + time[k][1]], rel=1e-5), k
    both = [r + u for r, u in zip(time["total_rollout_time"], time["total_update_time"], strict=True)]
    assert time["total_rollout+update_time"] == pytest.approx(both, rel=1e-5)
    assert [s for s, _ in scalars["time/eval_time"]] == [0, batch, 2 * batch]
    assert all(v > 0 for _, v in scalars["time/eval_time"])


def test_no_gymnasium_mask_keys_logged_as_metrics(trained_multi):
    scalars = read_scalars(trained_multi.run_dir)
    masks = [t for t in scalars if t.split("/", 1)[1].startswith("_")]
    assert not masks, f"mask entries logged as metrics: {masks}"


def test_both_vector_env_paths_log_the_same_tags(trained_multi, trained_single_video):
    multi = {t for t in read_scalars(trained_multi.run_dir) if not t.split("/", 1)[1].startswith("_")}
    single = set(read_scalars(trained_single_video.run_dir))
    assert multi == single


def test_checkpoints_exist_with_their_contents(trained):
    names = sorted(p.name for p in trained.run_dir.glob("*.pt"))
    assert names == ["ckpt_1.pt", "ckpt_2.pt", "final_ckpt.pt"]
    assert not list(trained.run_dir.glob("*.tmp"))
    num_envs = int(trained.args[trained.args.index("--num-envs") + 1])
    batch = num_envs * 50
    # ckpt_<k>.pt is written before iteration k runs: it holds k-1 completed iterations; final_ckpt.pt holds all 2
    for name, completed in (("ckpt_1.pt", 0), ("ckpt_2.pt", 1), ("final_ckpt.pt", 2)):
        ckpt = torch.load(trained.run_dir / name, weights_only=True)
        assert set(ckpt) >= CKPT_KEYS, set(ckpt)
        assert (ckpt["iteration"], ckpt["global_step"]) == (completed, completed * batch), name
        assert ckpt["args"]["env_id"] == "PushCube-v1" and ckpt["args"]["num_envs"] == num_envs
        (obs_dim,), (act_dim,) = ckpt["obs_shape"], ckpt["act_shape"]
        agent = ckpt["agent"]
        assert agent["actor_mean.0.weight"].shape == (256, obs_dim)
        assert agent["critic.0.weight"].shape == (256, obs_dim)
        assert agent["actor_mean.6.weight"].shape == (act_dim, 256)
        assert agent["critic.6.weight"].shape == (1, 256)
        assert agent["actor_logstd"].shape == (1, act_dim)
        assert bool(ckpt["optimizer"]["state"]) == (completed > 0)  # Adam moments exist once an update ran


def test_training_changed_the_weights(trained):
    first = torch.load(trained.run_dir / "ckpt_1.pt", weights_only=True)["agent"]
    final = torch.load(trained.run_dir / "final_ckpt.pt", weights_only=True)["agent"]
    assert not torch.equal(first["actor_mean.0.weight"], final["actor_mean.0.weight"])
    assert not torch.equal(first["critic.6.weight"], final["critic.6.weight"])


def test_checkpoint_loads_into_a_fresh_agent(trained_multi):
    from types import SimpleNamespace

    import gymnasium as gym

    import ppo

    ckpt = torch.load(trained_multi.run_dir / "final_ckpt.pt", weights_only=True)
    envs = SimpleNamespace(
        single_observation_space=gym.spaces.Box(-1, 1, shape=tuple(ckpt["obs_shape"])),
        single_action_space=gym.spaces.Box(-1, 1, shape=tuple(ckpt["act_shape"])),
    )
    agent = ppo.Agent(envs)
    ppo.load_agent(agent, ckpt, "final_ckpt.pt", envs)
    torch.testing.assert_close(agent.actor_logstd.detach(), ckpt["agent"]["actor_logstd"], rtol=0, atol=0)


def test_norm_obs_learns_its_statistics_and_evaluates_only_with_them(tmp_path_factory):
    run = _train(tmp_path_factory, "norm_obs", MULTI + ["--norm-obs"])  # in env workers: they normalise too
    first, final = (
        torch.load(run.run_dir / name, weights_only=True)["agent"] for name in ("ckpt_1.pt", "final_ckpt.pt")
    )
    assert int(first["obs_norm.count"]) == 0 and int(final["obs_norm.count"]) == 400  # after each update
    assert final["obs_norm.mean"].abs().max() > 0 and not torch.equal(final["obs_norm.var"], first["obs_norm.var"])
    rel = (run.run_dir / "final_ckpt.pt").relative_to(run.result.cwd)
    evaluate = [*evaluate_flags(rel), "--no-save-trajectory"]
    assert_user_error(run_ppo(evaluate, run.result.cwd, timeout=180), "does not fit", "--norm-obs")
    result = run_ppo(evaluate + ["--norm-obs"], run.result.cwd, timeout=180)
    assert result.returncode == 0, result.describe()


def evaluate_flags(checkpoint) -> list[str]:
    """`--evaluate` of a PushCube-v1 checkpoint on CPU, one eval env, no video."""
    flags = "--env-id PushCube-v1 --sim-backend cpu --evaluate --num-eval-envs 1 --no-capture-video".split()
    return [*flags, "--checkpoint", str(checkpoint)]


@pytest.fixture(scope="module")
def evaluated(trained_multi):
    ckpt = trained_multi.run_dir / "final_ckpt.pt"
    rel = ckpt.relative_to(trained_multi.result.cwd)  # the documented runs/<run>/final_ckpt.pt form
    result = run_ppo(evaluate_flags(rel), trained_multi.result.cwd, timeout=180)
    return result, ckpt


def test_evaluate_writes_metrics_beside_the_checkpoint(evaluated):
    result, ckpt = evaluated
    assert result.returncode == 0, result.describe()
    assert "Traceback" not in result.stderr
    out = ckpt.parent / "final_ckpt.eval.json"
    assert out.is_file()
    metrics = json.loads(out.read_text())
    assert 0.0 <= metrics["success_once"] <= 1.0
    assert metrics["num_episodes"] >= 1
    assert metrics["env_id"] == "PushCube-v1"
    assert metrics["checkpoint"].endswith("final_ckpt.pt")
    assert not list(ckpt.parent.glob("*.tmp"))


def test_evaluate_prints_the_metrics_it_writes(evaluated):
    result, ckpt = evaluated
    metrics = json.loads((ckpt.parent / "final_ckpt.eval.json").read_text())
    printed = json.loads(result.stdout[result.stdout.index("{") : result.stdout.rindex("}") + 1])
    assert printed["success_once"] == metrics["success_once"]
    assert printed["num_episodes"] == metrics["num_episodes"]


def assert_identical_runs(run_a, run_b):
    a, b = read_scalars(run_a.run_dir), read_scalars(run_b.run_dir)
    loss_tags = sorted(t for t in a if t.startswith("losses/"))
    assert {"losses/value_loss", "losses/policy_loss", "losses/approx_kl"} <= set(loss_tags)
    assert loss_tags == sorted(t for t in b if t.startswith("losses/"))
    for tag in loss_tags + ["train/return", "eval/return"]:
        assert a[tag] == b[tag], tag  # exact equality of steps and values
    wa = torch.load(run_a.run_dir / "final_ckpt.pt", weights_only=True)["agent"]
    wb = torch.load(run_b.run_dir / "final_ckpt.pt", weights_only=True)["agent"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_same_seed_gives_identical_losses_single_env(trained_single_novideo, trained_single_novideo_again):
    assert_identical_runs(trained_single_novideo, trained_single_novideo_again)


def test_capture_video_writes_mp4(trained_single_video):
    videos = list((trained_single_video.run_dir / "videos").rglob("*.mp4"))
    assert videos, "no .mp4 under videos/"
    assert all(v.stat().st_size > 1000 for v in videos)
    assert len(videos) == 3  # one per evaluation: iterations 1, 2 and the final one


@pytest.mark.parametrize("fixture", ["trained_single_novideo", "trained_multi"])
def test_no_capture_video_writes_none(request, fixture):
    trained = request.getfixturevalue(fixture)
    assert trained.result.returncode == 0, trained.result.describe()
    assert not list(trained.run_dir.rglob("*.mp4"))
    assert not (trained.run_dir / "videos").exists()
    assert (trained.run_dir / "final_ckpt.pt").is_file()


def test_resume_keeps_every_video_of_the_run_and_adds_its_own(tmp_path):
    import hashlib

    from conftest import TINY_TRAIN

    def videos(run_dir):
        return {str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest() for p in run_dir.rglob("*.mp4")}

    first = run_ppo(
        TINY_TRAIN + "--num-envs 1 --total-timesteps 50 --capture-video --save-train-video-freq 1 --exp-name v".split(),
        tmp_path,
    )
    assert first.returncode == 0, first.describe()
    run_dir = tmp_path / "runs" / "v"
    before = videos(run_dir)
    # evaluations at iteration 1 and after the last; the one training iteration
    assert sorted(before) == ["train_videos/0.mp4", "videos/0.mp4", "videos/1.mp4"], before
    resumed = run_ppo(["--resume", "runs/v/final_ckpt.pt", "--total-timesteps", "100"], tmp_path)
    assert resumed.returncode == 0, resumed.describe()
    after = videos(run_dir)
    assert {k: after.get(k) for k in before} == before, "a video of the first run was overwritten"
    assert sorted(set(after) - set(before)) == ["train_videos/1.mp4", "videos/2.mp4"], after
