"""Tasks other than PushCube: whole-episode evaluation by default (a horizon-100 task reaches eval metrics with no
--num-eval-steps; a task without a success criterion shows its return), and a two-robot task, whose actions are a
Dict, training on CPU env workers and evaluating its checkpoint; missing assets, asked for at a terminal and named in
one line without one."""

import json
import math
import os
import pty
import select
import signal
import sys
import threading
import time
import zipfile
from pathlib import Path

import pytest
import torch
from conftest import PPO_PATH, REPO, assert_user_error, read_scalars, run_dirs, run_ppo, single_run_dir

import ppo

SHORT = (
    "--sim-backend cpu --num-envs 2 --env-workers 2 --num-steps 20 --total-timesteps 40 --num-minibatches 2 "
    "--num-eval-envs 2 --eval-freq 1 --no-capture-video"
).split()


@pytest.fixture(scope="module")
def registered():
    import mani_skill.envs  # noqa: F401  (registers the tasks)


@pytest.mark.parametrize(
    "env_id, given, expected, said",
    [
        ("PushT-v1", None, 100, None),  # its horizon
        ("PushCube-v1", None, 50, None),
        ("Empty-v1", None, 1000, "note: evaluations stop at 1000 steps, not Empty-v1's 200000"),  # the cap, said
        ("PushT-v1", 30, 30, "WARNING: --num-eval-steps 30 is below PushT-v1's max episode steps (100)"),
        ("PushT-v1", 150, 150, None),  # a given value wins
    ],
)
def test_eval_steps_default_to_the_tasks_whole_episode(registered, capsys, env_id, given, expected, said):
    args = ppo.Args(env_id=env_id, num_eval_steps=given)
    ppo.check_task(args)
    assert args.num_eval_steps == expected
    out = capsys.readouterr().out
    assert (said in out) if said else out == "", out


@pytest.mark.slow
def test_a_horizon_100_task_reaches_eval_metrics_with_the_defaults(tmp_path):
    result = run_ppo(["--env-id", "PushT-v1", *SHORT], tmp_path, timeout=300)
    assert result.returncode == 0, result.describe()
    assert "WARNING" not in result.stdout
    scalars = read_scalars(single_run_dir(tmp_path))
    assert [s for s, _ in scalars["eval/success_once"]] == [0, 40]  # iteration 1 and after the last
    assert all(math.isfinite(v) for _, v in scalars["eval/success_once"] + scalars["eval/return"])
    assert [v for _, v in scalars["eval/episode_len"]] == [100.0, 100.0]  # whole episodes
    assert "eval success_once nan" not in result.stdout.split("\n", 2)[-1]


@pytest.mark.slow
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
    evaluated = run_ppo(
        (
            "--env-id TwoRobotPickCube-v1 --sim-backend cpu --num-eval-envs 2 --evaluate --checkpoint "
            "runs/two/final_ckpt.pt"
        ).split(),
        cwd,
        timeout=300,
    )
    assert evaluated.returncode == 0, evaluated.describe()
    return cwd / "runs" / "two"


@pytest.mark.slow
def test_a_two_robot_task_trains_on_cpu_env_workers(two_robots):
    ckpt = torch.load(two_robots / "final_ckpt.pt", weights_only=True)
    assert ckpt["act_shape"] == [16] and ckpt["global_step"] == 40  # the two arms' actions as one flat vector
    assert ckpt["agent"]["actor_logstd"].shape == (1, 16)


@pytest.mark.slow
def test_a_two_robot_checkpoint_evaluates_with_its_trajectory(two_robots):
    import h5py

    metrics = json.loads((two_robots / "final_ckpt.eval.json").read_text())
    assert metrics["num_episodes"] == 2 and math.isfinite(metrics["success_once"])
    with h5py.File(two_robots / "test_videos" / "trajectory.h5") as f:
        assert f["traj_0"]["actions"].shape == (100, 16)  # the two arms' actions as the policy gives them


@pytest.mark.slow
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


# ------------------------------------------------------------------------------------------------------ missing assets
# Offline: MS_ASSET_DIR (read as mani_skill is imported) names an empty folder, and ManiSkill's prompt is not skipped.
# A download that succeeds is shown with a stand-in asset: PushCube-v1 made to list a local zip as one it needs.
FAKE_ASSET = """import sys
sys.path.insert(0, {repo!r})
import mani_skill.envs
from mani_skill.utils import assets
from mani_skill.utils.registration import REGISTERED_ENVS
assets.DATA_SOURCES["stand_in"] = assets.DataSource("task_assets", url="file://{zip}", target_path="stand_in")
REGISTERED_ENVS["PushCube-v1"].asset_download_ids = ["stand_in"]
import ppo
if __name__ == "__main__":
    ppo.main()
"""


@pytest.fixture
def offline(tmp_path, monkeypatch):
    monkeypatch.setenv("MS_ASSET_DIR", str(tmp_path / "assets"))
    monkeypatch.delenv("MS_SKIP_ASSET_DOWNLOAD_PROMPT", raising=False)
    return tmp_path


def stand_in_asset(cwd: Path) -> Path:
    """A script that runs ppo.py with PushCube-v1 needing a stand-in asset, a local zip that downloads offline."""
    archive = cwd / "stand_in.zip"
    with zipfile.ZipFile(archive, "w") as z:
        z.writestr("stand_in/README", "a stand-in asset")
    script = cwd / "ppo_with_stand_in.py"
    script.write_text(FAKE_ASSET.format(repo=str(REPO), zip=archive))
    return script


@pytest.mark.slow
@pytest.mark.parametrize(
    "env_id, envs, asset_id",
    [
        (
            "PickSingleYCB-v1",
            ["--num-envs", "2", "--env-workers", "2"],
            "ycb",
        ),  # the task's objects, in CPU env workers
        ("PickCubeWidowXAI-v1", ["--num-envs", "1"], "widowxai"),  # its robot (passed up by its __init__), one env
    ],
)
def test_missing_assets_are_one_line_with_no_terminal(offline, env_id, envs, asset_id):
    result = run_ppo(["--env-id", env_id, *SHORT, *envs], offline / "run", timeout=120)
    last = assert_user_error(
        result,
        f"{env_id} needs assets that are not downloaded ({asset_id}); fetch them with "
        f"`python -m mani_skill.utils.download_asset {asset_id}`",
    )
    assert result.stderr.strip() == last, result.describe()
    assert "(y|n)" not in result.stdout + result.stderr and "env worker" not in result.stdout + result.stderr
    assert not run_dirs(offline / "run")  # nothing written


def at_a_terminal(argv: list[str], cwd: Path, answer: str, timeout: float = 240) -> tuple[int, str]:
    """Runs argv on a pseudo-terminal, answering `answer` to ManiSkill's (y|n) prompt; its exit code and output."""
    pid, fd = pty.fork()
    if pid == 0:
        os.chdir(cwd)
        os.execv(sys.executable, [sys.executable, *argv])
    out, answered, deadline = b"", False, time.time() + timeout
    while time.time() < deadline:
        if select.select([fd], [], [], 1.0)[0]:
            try:
                chunk = os.read(fd, 4096)
            except OSError:  # the other end closed: the run is over
                break
            if not chunk:
                break
            out += chunk
        if b"(y|n)" in out and not answered:
            os.write(fd, answer.encode() + b"\n")
            answered = True
    else:
        os.kill(pid, signal.SIGKILL)
    os.close(fd)
    return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]), out.decode(errors="replace").replace("\r\n", "\n")


@pytest.mark.slow
def test_at_a_terminal_no_is_one_line_and_a_non_zero_exit(offline):
    code, out = at_a_terminal([str(PPO_PATH), "--env-id", "PickSingleYCB-v1", *SHORT], offline, "n")
    assert code == 1, out
    assert out.count("(y|n)") == 1 and "PickSingleYCB-v1 needs assets that are not downloaded (ycb). Download" in out
    assert out.strip().splitlines()[-1] == (
        "error: PickSingleYCB-v1 needs assets that are not downloaded (ycb); fetch "
        "them with `python -m mani_skill.utils.download_asset ycb`"
    ), out
    assert "Traceback" not in out and "env worker" not in out


@pytest.mark.slow
def test_at_a_terminal_yes_downloads_once_in_the_trainer_then_trains(offline):
    code, out = at_a_terminal([str(stand_in_asset(offline)), "--env-id", "PushCube-v1", *SHORT], offline, "y")
    assert code == 0, out
    assert out.count("(y|n)") == 1 and out.count("Downloading file://") == 1, out
    assert (offline / "assets" / "data" / "stand_in" / "README").is_file()  # ManiSkill keeps them in data/
    assert out.strip().splitlines()[-1].startswith("done: 40 steps in"), out


@pytest.mark.slow
def test_a_skipped_prompt_downloads_once_in_the_trainer_not_in_each_worker(offline, monkeypatch):
    monkeypatch.setenv("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    result = run_ppo(["--env-id", "PushCube-v1", *SHORT], offline, timeout=240, script=stand_in_asset(offline))
    assert result.returncode == 0, result.describe()
    assert result.stdout.count("Downloading file://") == 1, result.describe()
    offline_run = run_ppo(["--env-id", "PickSingleYCB-v1", *SHORT], offline / "ycb", timeout=120)
    assert_user_error(
        offline_run,
        "PickSingleYCB-v1 needs assets that are not downloaded (ycb), and downloading them failed (URLError: ",
        "fetch them with `python -m mani_skill.utils.download_asset ycb`",
    )
    assert offline_run.stdout.count("Downloading https://") == 1 and "env worker" not in offline_run.stderr
