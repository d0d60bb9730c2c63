"""torchrun data parallelism on CPU (gloo, 2 ranks on this 2-core machine): the K-rank update equals the one-process
update over the same data, from rank 0's parameters; a real 2-rank PushCube-v1 run logs once and leaves a
checkpoint that --evaluate and --resume take; Ctrl-C stops every rank after the same iteration; a rank that dies ends
the job in bounded time with nothing left running."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import psutil
import pytest
import torch
from conftest import PPO_PATH, LiveRun, read_scalars, run_ppo

import ppo

pytestmark = pytest.mark.slow  # every test starts a torchrun job

TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]


# ------------------------------------------------------------------------------------------ the update over 2 ranks
def fixed_batch():
    """An agent and a rollout of 16 steps of 4 envs (6-dim observations, 2-dim actions), all from fixed seeds."""
    torch.manual_seed(0)
    envs = SimpleNamespace(
        single_observation_space=SimpleNamespace(shape=(6,)), single_action_space=SimpleNamespace(shape=(2,))
    )
    agent = ppo.Agent(envs)
    g = torch.Generator().manual_seed(1)
    buf = ppo.Rollout.empty(16, 4, (6,), (2,), "cpu")
    buf.obs.copy_(torch.randn(buf.obs.shape, generator=g))
    buf.actions.copy_(torch.randn(buf.actions.shape, generator=g))
    with torch.no_grad():
        _, logprob, _, value = agent.get_action_and_value(buf.obs.flatten(0, 1), buf.actions.flatten(0, 1))
    buf.logprobs.copy_(logprob.view(16, 4))
    buf.values.copy_(value.view(16, 4))
    advantages = torch.randn((16, 4), generator=g) * torch.tensor([1.0, 1.0, 3.0, 3.0])  # the ranks' shares differ
    return agent, buf, advantages, advantages + buf.values


def update(agent, buf, advantages, returns, target_kl) -> int:
    """ppo_update with full-batch minibatches (so that the order of the samples cannot matter); its optimizer steps."""
    args = ppo.Args(num_minibatches=1, update_epochs=4, target_kl=target_kl, learning_rate=1e-3, mean_l2_coef=0.01)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    ppo.ppo_update(agent, optimizer, buf, advantages, returns, args)
    return int(next(iter(optimizer.state.values()))["step"]) if optimizer.state else 0


def kl_of_each_share_after_one_step():
    agent, buf, advantages, returns = fixed_batch()
    update_args = ppo.Args(num_minibatches=1, update_epochs=1, target_kl=None, learning_rate=1e-3, mean_l2_coef=0.01)
    ppo.ppo_update(
        agent, torch.optim.Adam(agent.parameters(), lr=1e-3, eps=1e-5), buf, advantages, returns, update_args
    )
    kls = []
    for share in (slice(0, 2), slice(2, 4)):
        with torch.no_grad():
            _, logprob, _, _ = agent.get_action_and_value(
                buf.obs[:, share].flatten(0, 1), buf.actions[:, share].flatten(0, 1)
            )
        logratio = logprob - buf.logprobs[:, share].flatten()
        kls.append(float(((logratio.exp() - 1) - logratio).mean()))
    return kls


def two_rank_check(tmp_path, check, *extra):
    """tests/ddp_checks.py CHECK under torchrun: what each of the 2 ranks ended with."""
    result = subprocess.run(
        [*TORCHRUN, str(Path(__file__).with_name("ddp_checks.py")), check, str(tmp_path), *extra],
        capture_output=True,
        text=True,
        timeout=180,
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]


@pytest.mark.parametrize("case", ["no_kl_stop", "kl_stop_between_the_ranks_own_kls"])
def test_two_rank_update_equals_the_one_process_update(tmp_path, case):
    target_kl = None
    if case != "no_kl_stop":
        low, high = sorted(kl_of_each_share_after_one_step())
        assert high > 1.5 * low, (low, high)  # the shares' KLs differ: local decisions would differ
        target_kl = low + 0.75 * (high - low)  # above the mean of the two: the global decision goes on
    agent, buf, advantages, returns = fixed_batch()
    steps = update(agent, buf, advantages, returns, target_kl)
    reference = torch.nn.utils.parameters_to_vector(agent.parameters()).detach()
    ranks = two_rank_check(tmp_path, "update", "none" if target_kl is None else repr(target_kl))
    assert ranks[0]["steps"] == ranks[1]["steps"] == steps >= 2, ([r["steps"] for r in ranks], steps)
    assert torch.equal(ranks[0]["params"], ranks[1]["params"])
    torch.testing.assert_close(ranks[0]["params"], reference, rtol=1e-4, atol=1e-5)


def test_every_rank_starts_from_rank_0s_parameters(tmp_path):
    from ddp_checks import agent_spaces

    ranks = two_rank_check(tmp_path, "same_start")  # rank r made its agent from seed 100 + r
    assert torch.equal(ranks[0]["params"], ranks[1]["params"])
    own = []
    for seed in (100, 101):
        torch.manual_seed(seed)
        own.append(torch.nn.utils.parameters_to_vector(ppo.Agent(agent_spaces()).parameters()).detach())
    # rank 0's (to float rounding: torchrun runs the ranks' orthogonal initialisation on one thread)
    torch.testing.assert_close(ranks[1]["params"], own[0], rtol=0, atol=1e-5)
    assert (ranks[1]["params"] - own[1]).abs().max() > 0.1


def obs_batches() -> list[list[torch.Tensor]]:
    """Two updates' observations for each of 2 ranks, of unlike means and spreads."""
    gen = torch.Generator().manual_seed(6)
    return [[torch.randn(40, 3, generator=gen) * (1 + 3 * r) + 2 * u - r for u in range(2)] for r in range(2)]


def test_every_rank_normalises_by_the_statistics_of_all_the_ranks_observations(tmp_path):
    ranks = two_rank_check(tmp_path, "obs_norm")
    assert all(torch.equal(ranks[0][k], ranks[1][k]) for k in ("mean", "var", "count"))
    seen = torch.cat([batch for batches in obs_batches() for batch in batches]).double()
    assert int(ranks[0]["count"]) == len(seen)
    torch.testing.assert_close(ranks[0]["mean"].double(), seen.mean(0), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ranks[0]["var"].double(), seen.var(0, unbiased=False), rtol=1e-4, atol=1e-5)


def test_every_rank_names_a_new_run_with_rank_0s_time(tmp_path):
    ranks = two_rank_check(tmp_path, "run_dir")  # rank 1's clock runs 1,000 s ahead of rank 0's
    assert ranks[0]["name"] == ranks[1]["name"], ranks
    assert re.fullmatch(r"runs/PushCube-v1__ppo__3__\d+", ranks[0]["name"]), ranks


# ------------------------------------------------------------------------------------------- real 2-rank PushCube runs
# 4 envs over 2 ranks: each rank's 2 in a CPU env worker of its own (the node's 2 cores split between the ranks).
# 4 iterations of 200 steps (all ranks' envs), a checkpoint at each.
RUN = (
    "--env-id PushCube-v1 --sim-backend cpu --num-envs 4 --num-steps 50 --num-minibatches 2 --update-epochs 2 "
    "--num-eval-envs 1 --eval-freq 1 --no-capture-video --seed 4"
).split()
ITER_LINE = re.compile(r"^iter (\d+)/(\d+) \| step (\d+)", re.M)


def torchrun(args, cwd, timeout=300, script=PPO_PATH):
    start = time.time()
    proc = subprocess.run(
        [*TORCHRUN, str(script), *args],
        cwd=cwd,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return SimpleNamespace(
        returncode=proc.returncode,
        stdout=proc.stdout,
        stderr=proc.stderr,
        elapsed=time.time() - start,
        describe=lambda: f"rc={proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}",
    )


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("two_ranks")
    result = torchrun(RUN + ["--total-timesteps", "800", "--exp-name", "ddp", "--save-train-video-freq", "4"], cwd)
    assert result.returncode == 0, result.describe()
    return cwd, cwd / "runs" / "ddp", result


def test_two_ranks_train_log_once_and_keep_one_set_of_parameters(two_ranks):
    cwd, run_dir, result = two_ranks
    assert [p.name for p in (cwd / "runs").iterdir()] == ["ddp"]
    assert len(list(run_dir.glob("events.out.tfevents.*"))) == 1  # the main rank's
    assert [int(m.group(1)) for m in ITER_LINE.finditer(result.stdout)] == [1, 2, 3, 4]  # printed once, not per rank
    assert "4 envs, 2 ranks" in result.stdout
    assert "Traceback" not in result.stderr
    ckpt = torch.load(run_dir / "final_ckpt.pt", weights_only=True)
    assert ckpt["ranks"] == 2 and ckpt["global_step"] == 800 and ckpt["iteration"] == 4
    scalars = read_scalars(run_dir)
    assert [s for s, _ in scalars["losses/value_loss"]] == [200, 400, 600, 800]  # the global step: both ranks' envs


def test_each_rank_records_its_training_videos_into_its_own_folder(two_ranks):
    _, run_dir, _ = two_ranks
    videos = sorted(str(p.relative_to(run_dir / "train_videos")) for p in (run_dir / "train_videos").rglob("*.mp4"))
    # --save-train-video-freq 4: the first iteration's 50 steps of each of a rank's 2 envs, in a CPU env worker
    assert videos == [f"rank{r}/env{i}/0.mp4" for r in range(2) for i in range(2)], videos


def test_a_two_rank_checkpoint_evaluates_in_one_process(two_ranks):
    cwd, run_dir, _ = two_ranks
    result = run_ppo(
        [
            "--env-id",
            "PushCube-v1",
            "--sim-backend",
            "cpu",
            "--num-eval-envs",
            "1",
            "--evaluate",
            "--no-save-trajectory",
            "--checkpoint",
            str(run_dir / "final_ckpt.pt"),
        ],
        cwd,
        timeout=180,
    )
    assert result.returncode == 0, result.describe()
    assert (run_dir / "final_ckpt.eval.json").is_file()


def test_uneven_env_split_is_one_error_printed_once(tmp_path):
    result = torchrun(
        RUN + ["--num-envs", "3", "--num-minibatches", "1", "--total-timesteps", "600"], tmp_path, timeout=120
    )
    assert result.returncode != 0
    lines = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert lines == [
        "error: --num-envs 3 does not split evenly over the 2 ranks of this torchrun job; pick a multiple of 2"
    ], result.describe()
    assert 'Traceback (most recent call last):\n  File "' + str(PPO_PATH) not in result.stderr


def test_one_process_a_node_downloads_missing_assets_while_the_others_wait(tmp_path, monkeypatch):
    """MS_SKIP_ASSET_DOWNLOAD_PROMPT: ManiSkill's go-ahead to download, taken once by the node's local rank 0."""
    from test_tasks import stand_in_asset

    monkeypatch.setenv("MS_ASSET_DIR", str(tmp_path / "assets"))
    monkeypatch.setenv("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    result = torchrun(RUN + ["--total-timesteps", "200"], tmp_path, script=stand_in_asset(tmp_path))
    assert result.returncode == 0, result.describe()
    assert result.stdout.count("Downloading file://") == 1, result.describe()
    assert "iter 1/1 | step 200" in result.stdout


def rank_processes(live) -> list[psutil.Process]:
    """The torchrun job's ranks: the children of torchrun that run ppo.py."""
    ranks = []
    for p in live.main.children():
        try:
            if str(PPO_PATH) in " ".join(p.cmdline()):
                ranks.append(p)
        except psutil.Error:
            pass
    return sorted(ranks, key=lambda p: int(p.environ()["RANK"]))  # ranks[r] is rank r


def live_job(cwd, args, action, timeout=120):
    """torchrun + ppo.py in its own session; `action(live)` signals it once iteration 2 has begun."""
    live = LiveRun(args, cwd, launcher=TORCHRUN)
    try:
        live.wait_for("iter 2/", timeout=240)
        ranks = rank_processes(live)
        assert len(ranks) == 2, [p.cmdline() for p in ranks]
        live.record_descendants()
        signalled = time.time()
        action(live, ranks)
        result = live.finish(timeout)
        return SimpleNamespace(
            result=result,
            seconds=time.time() - signalled,
            survivors=live.survivors(),
            seen=len(live.seen),
            run_dir=cwd / "runs" / args[args.index("--exp-name") + 1],
        )
    finally:
        live.kill_all()


LONG = RUN + ["--total-timesteps", "100000", "--eval-freq", "1000"]


@pytest.fixture(scope="module")
def ctrl_c(tmp_path_factory):
    """Ctrl-C in the terminal: SIGINT to torchrun's process group; torchrun passes it on to every rank."""
    return live_job(
        tmp_path_factory.mktemp("ctrl_c"),
        LONG + ["--exp-name", "stop"],
        lambda live, ranks: os.killpg(live.proc.pid, signal.SIGINT),
    )


def test_ctrl_c_stops_every_rank_after_the_same_iteration(ctrl_c):
    result = ctrl_c.result
    assert ctrl_c.seconds < 30, "torchrun's grace period before its SIGKILL is 30 s"
    assert 'Traceback (most recent call last):\n  File "' + str(PPO_PATH) not in result.stderr, result.stderr
    assert result.stderr.count("stopped by SIGINT") == 1, result.stderr  # said once, by the main rank
    assert re.search(
        r"^resume with: torchrun --nproc-per-node 2 ppo\.py --resume runs/stop/last_ckpt\.pt$", result.stderr, re.M
    ), result.stderr
    codes = re.findall(r"exitcode\s*:\s*(-?\d+)", result.stderr)
    assert codes == [] or set(codes) == {"130"}, codes  # torchrun reports the ranks that ended non-zero: 130 each
    ckpt = torch.load(ctrl_c.run_dir / "last_ckpt.pt", weights_only=True)
    done = max(int(m.group(1)) for m in ITER_LINE.finditer(result.stdout))
    assert ckpt["iteration"] == done >= 2 and ckpt["global_step"] == done * 200
    assert ctrl_c.seen >= 6 and ctrl_c.survivors == [], ctrl_c.survivors  # 2 ranks, their fork servers and workers


def test_resume_under_torchrun_continues_the_run(ctrl_c):
    cwd, ckpt = ctrl_c.run_dir.parent.parent, torch.load(ctrl_c.run_dir / "last_ckpt.pt", weights_only=True)
    done = ckpt["iteration"]
    result = torchrun(["--resume", "runs/stop/last_ckpt.pt", "--total-timesteps", str((done + 2) * 200)], cwd)
    assert result.returncode == 0, result.describe()
    assert [int(m.group(1)) for m in ITER_LINE.finditer(result.stdout)] == [done + 1, done + 2]
    final = torch.load(ctrl_c.run_dir / "final_ckpt.pt", weights_only=True)
    assert final["iteration"] == done + 2 and final["global_step"] == (done + 2) * 200


def test_resume_on_one_process_says_the_split_changed(ctrl_c, tmp_path):
    import shutil

    shutil.copytree(ctrl_c.run_dir, tmp_path / "runs" / "stop")
    done = torch.load(ctrl_c.run_dir / "last_ckpt.pt", weights_only=True)["iteration"]
    result = run_ppo(["--resume", "runs/stop/last_ckpt.pt", "--total-timesteps", str((done + 1) * 200)], tmp_path)
    assert result.returncode == 0, result.describe()
    assert "note: the run went on 2 rank(s) and now on 1: 4 of its 4 envs each" in result.stdout


def test_a_rank_that_dies_ends_the_job_with_nothing_left_running(tmp_path):
    job = live_job(tmp_path, LONG + ["--exp-name", "killed"], lambda live, ranks: ranks[1].kill())
    assert job.result.returncode != 0
    assert job.seconds < 60, f"{job.seconds:.0f}s from the rank's death to the job's end"
    assert f'File "{PPO_PATH}"' not in job.result.stderr, job.result.stderr  # the surviving rank's exit is clean
    errors = [line for line in job.result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and errors[0].startswith("error: rank 0: lost the other ranks of this torchrun job ("), (
        errors
    )
    assert job.seen >= 6 and job.survivors == [], job.survivors
    checkpoints = sorted(job.run_dir.glob("ckpt_*.pt"))
    assert checkpoints and torch.load(checkpoints[-1], weights_only=True)["iteration"] == 0  # --eval-freq 1000


# ------------------------------------------------------------------ rank 0 busy (an evaluation) while the others wait
# SIGSTOP to rank 0 stands for a long evaluation: rank 1 waits in the update's first exchange meanwhile.
def wait_for_line(live, text: str, timeout: float) -> float:
    deadline = time.time() + timeout
    while text not in live.stderr():
        assert time.time() < deadline, f"no {text!r} within {timeout:.0f}s\n{live.describe()}"
        time.sleep(0.1)
    return time.time()


def test_a_pause_of_rank_0_within_the_rank_timeout_leaves_the_job_running(tmp_path):
    def pause(live, ranks):
        ranks[0].suspend()
        time.sleep(8)  # > 0: rank 1 is left waiting; < --rank-timeout
        ranks[0].resume()

    job = live_job(tmp_path, RUN + ["--total-timesteps", "3000", "--rank-timeout", "20", "--exp-name", "pause"], pause)
    assert job.result.returncode == 0, job.result.describe()
    assert [int(m.group(1)) for m in ITER_LINE.finditer(job.result.stdout)][-1] == 15
    assert torch.load(job.run_dir / "final_ckpt.pt", weights_only=True)["global_step"] == 3000


def test_a_pause_of_rank_0_past_the_rank_timeout_ends_the_job_in_one_line(tmp_path):
    waited = {}

    def pause(live, ranks):
        ranks[0].suspend()
        start = time.time()
        waited["s"] = wait_for_line(live, "error: rank 1: lost the other ranks", timeout=60) - start
        ranks[0].resume()  # torchrun has asked it to stop: it finds rank 1 gone and ends too

    job = live_job(tmp_path, LONG + ["--rank-timeout", "10", "--exp-name", "timeout"], pause)
    assert 10 <= waited["s"] < 25, f"rank 1 waited {waited['s']:.0f}s with --rank-timeout 10"
    assert job.result.returncode != 0
    assert f'File "{PPO_PATH}"' not in job.result.stderr, job.result.stderr
    errors = [line for line in job.result.stderr.splitlines() if line.startswith("error: rank 1:")]
    assert len(errors) == 1 and "--rank-timeout" in errors[0], errors
    assert job.survivors == [], job.survivors


def test_a_rank_killed_while_rank_0_pauses_ends_the_job_within_the_rank_timeout(tmp_path):
    def pause_then_kill(live, ranks):
        ranks[0].suspend()
        time.sleep(2)
        ranks[0].kill()

    job = live_job(tmp_path, LONG + ["--rank-timeout", "120", "--exp-name", "killed"], pause_then_kill)
    assert job.result.returncode != 0 and job.seconds < 60, f"{job.seconds:.0f}s, --rank-timeout 120"
    errors = [line for line in job.result.stderr.splitlines() if line.startswith("error:")]
    assert errors and errors[0].startswith("error: rank 1: lost the other ranks of this torchrun job ("), errors
    assert job.survivors == [], job.survivors
