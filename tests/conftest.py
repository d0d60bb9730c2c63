"""Shared helpers for the ppo.py test suite.

Every training/evaluation run goes through `run_ppo`, a subprocess of ppo.py whose cwd is a pytest tmp dir, so
nothing is ever written to the repository's own runs/ directory.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PPO_PATH = REPO / "ppo.py"

if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

# Tiny-but-real training settings: one PushCube episode (50-step horizon) per env per iteration, 2 iterations.
TINY_TRAIN = ["--env-id", "PushCube-v1", "--sim-backend", "cpu", "--num-steps", "50", "--num-minibatches", "2",
              "--update-epochs", "2", "--num-eval-envs", "1", "--num-eval-steps", "50", "--eval-freq", "1", "--seed", "3"]


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str
    elapsed: float
    cwd: Path

    def last_stderr_line(self) -> str:
        lines = [line for line in self.stderr.splitlines() if line.strip()]
        return lines[-1] if lines else ""

    def describe(self) -> str:
        return (f"rc={self.returncode} in {self.elapsed:.1f}s\n--- stdout (tail) ---\n{self.stdout[-3000:]}\n"
                f"--- stderr (tail) ---\n{self.stderr[-3000:]}")


def run_ppo(args, cwd, env=None, timeout=240, python_flags=(), script=PPO_PATH) -> Result:
    """Runs `python ppo.py *args` with cwd `cwd` (a tmp dir); `env` entries are added to a copy of os.environ."""
    full_env = dict(os.environ)
    full_env.pop("CUDA_VISIBLE_DEVICES", None)
    if env:
        full_env.update(env)
    cwd = Path(cwd)
    cwd.mkdir(parents=True, exist_ok=True)
    start = time.time()
    proc = subprocess.run([sys.executable, *python_flags, str(script), *map(str, args)], cwd=cwd, env=full_env,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout)  # no terminal
    return Result(proc.returncode, proc.stdout, proc.stderr, time.time() - start, cwd)


def run_dirs(cwd) -> list[Path]:
    runs = Path(cwd) / "runs"
    return sorted(p for p in runs.iterdir() if p.is_dir()) if runs.is_dir() else []


def single_run_dir(cwd) -> Path:
    dirs = run_dirs(cwd)
    assert len(dirs) == 1, f"expected exactly one run directory under {cwd}/runs, found {dirs}"
    return dirs[0]


def read_scalars(run_dir) -> dict[str, list[tuple[int, float]]]:
    """All TensorBoard scalars of a run directory: {tag: [(step, value), ...]} in logging order."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir = Path(run_dir)
    assert list(run_dir.glob("events.out.tfevents.*")), f"no TensorBoard event file in {run_dir}"
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@dataclass
class TrainedRun:
    result: Result
    run_dir: Path
    args: list


def _train(tmp_path_factory, name, extra) -> TrainedRun:
    cwd = tmp_path_factory.mktemp(name)
    args = TINY_TRAIN + extra
    result = run_ppo(args, cwd)
    assert result.returncode == 0, result.describe()
    return TrainedRun(result, single_run_dir(cwd), args)


MULTI = ["--num-envs", "4", "--env-workers", "2", "--total-timesteps", "400", "--no-capture-video"]


@pytest.fixture(scope="session")
def trained_multi(tmp_path_factory) -> TrainedRun:
    """num_envs 4 in 2 env worker processes of 2 envs (the EnvWorkerPool path), no video: 2 iterations of 200 steps."""
    return _train(tmp_path_factory, "multi", MULTI)


@pytest.fixture(scope="session")
def trained_multi_again(tmp_path_factory) -> TrainedRun:
    """Exactly the same command as trained_multi, in another directory: for the determinism check."""
    return _train(tmp_path_factory, "multi_again", MULTI)


@pytest.fixture(scope="session")
def trained_single_video(tmp_path_factory) -> TrainedRun:
    """num_envs 1 (in-process ManiSkillVectorEnv path) with evaluation videos."""
    return _train(tmp_path_factory, "single_video", ["--num-envs", "1", "--total-timesteps", "100", "--capture-video"])


SINGLE_NOVIDEO = ["--num-envs", "1", "--total-timesteps", "100", "--no-capture-video"]


@pytest.fixture(scope="session")
def trained_single_novideo(tmp_path_factory) -> TrainedRun:
    """num_envs 1 without videos."""
    return _train(tmp_path_factory, "single_novideo", SINGLE_NOVIDEO)


@pytest.fixture(scope="session")
def trained_single_novideo_again(tmp_path_factory) -> TrainedRun:
    """Exactly the same command as trained_single_novideo, in another directory: for the determinism check."""
    return _train(tmp_path_factory, "single_novideo_again", SINGLE_NOVIDEO)


def assert_user_error(result: Result, *fragments) -> str:
    """A user mistake: non-zero exit, no traceback, and a last stderr line "error: ..." holding every fragment."""
    assert result.returncode != 0, result.describe()
    assert "Traceback" not in result.stderr, result.describe()
    last = result.last_stderr_line()
    assert last.startswith("error:"), result.describe()
    for fragment in fragments:
        assert fragment in last, f"{fragment!r} not in the error line {last!r}"
    return last
