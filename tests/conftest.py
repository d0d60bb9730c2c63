"""Shared helpers and runs of the ppo.py test suite.

Every training/evaluation run is a subprocess of ppo.py whose cwd is a pytest tmp dir (`run_ppo`, or `LiveRun` for a
run that the tests signal), so nothing is ever written to the repository's own runs/ directory. The runs that several
test files look at are session fixtures here; a test that starts a run, or uses a fixture that does, is marked `slow`
(`pytest -m "not slow"` is the quick tier for the edit loop).
"""

from __future__ import annotations

import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import psutil
import pytest
import torch

REPO = Path(__file__).resolve().parent.parent
PPO_PATH = REPO / "ppo.py"

if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

# Tiny-but-real training settings: one PushCube episode (50-step horizon) per env per iteration, 2 iterations.
TINY_TRAIN = (
    "--env-id PushCube-v1 --sim-backend cpu --num-steps 50 --num-minibatches 2 --update-epochs 2 --num-eval-envs 1 "
    "--num-eval-steps 50 --eval-freq 1 --seed 3"
).split()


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
        return (
            f"rc={self.returncode} in {self.elapsed:.1f}s\n--- stdout (tail) ---\n{self.stdout[-3000:]}\n"
            f"--- stderr (tail) ---\n{self.stderr[-3000:]}"
        )


def run_ppo(args, cwd, env=None, timeout=240, python_flags=(), script=PPO_PATH) -> Result:
    """Runs `python ppo.py *args` with cwd `cwd` (a tmp dir); `env` entries are added to a copy of os.environ."""
    full_env = dict(os.environ)
    full_env.pop("CUDA_VISIBLE_DEVICES", None)
    if env:
        full_env.update(env)
    cwd = Path(cwd)
    cwd.mkdir(parents=True, exist_ok=True)
    start = time.time()
    proc = subprocess.run(
        [sys.executable, *python_flags, str(script), *map(str, args)],
        cwd=cwd,
        env=full_env,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=timeout,
    )  # no terminal
    return Result(proc.returncode, proc.stdout, proc.stderr, time.time() - start, cwd)


def run_dirs(cwd) -> list[Path]:
    runs = Path(cwd) / "runs"
    return sorted(p for p in runs.iterdir() if p.is_dir()) if runs.is_dir() else []


def single_run_dir(cwd) -> Path:
    dirs = run_dirs(cwd)
    assert len(dirs) == 1, f"expected exactly one run directory under {cwd}/runs, found {dirs}"
    return dirs[0]


SESSION_START = "(session start)"  # read_scalars(..., raw=True)'s entry for a writer that restarted at a step


def read_scalars(path, raw: bool = False) -> dict[str, list[tuple[int, float]]]:
    """The TensorBoard scalars of a run directory (or of one event file): {tag: [(step, value), ...]} in logging order.

    By default as TensorBoard shows them: where a resumed run's writer restarted at a step (its purge_step), what an
    earlier event file logged from that step on is dropped. With raw=True, every event file as written, in file order,
    with nothing dropped, and each writer restart listed under SESSION_START as (the step it purges from, nan)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.backend.event_processing.event_file_loader import LegacyEventFileLoader
    from tensorboard.compat.proto.event_pb2 import SessionLog

    path = Path(path)
    files = [path] if path.is_file() else sorted(path.glob("events.out.tfevents.*"))
    assert files, f"no TensorBoard event file in {path}"
    if not raw:
        acc = EventAccumulator(str(path), size_guidance={"scalars": 0})
        acc.Reload()
        return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    scalars: dict[str, list[tuple[int, float]]] = {}
    for file in files:
        for event in LegacyEventFileLoader(str(file)).Load():
            if event.HasField("session_log") and event.session_log.status == SessionLog.START:
                scalars.setdefault(SESSION_START, []).append((event.step, math.nan))
            for value in event.summary.value:
                if value.WhichOneof("value") == "simple_value":
                    scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return scalars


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


# ----------------------------------------------------------------------------------- the stopped and resumed runs
BASE = (
    "--env-id PushCube-v1 --sim-backend cpu --num-eval-envs 1 --num-steps 50 --num-minibatches 2 --no-capture-video"
).split()
WORKERS = BASE + ["--num-envs", "2", "--env-workers", "2"]  # one env worker process per env: the EnvWorkerPool path
BATCH = 100  # 2 envs * 50 steps
# A and B of the resume tests: 4 iterations, a checkpoint before each (ckpt_<k+1>.pt holds k completed iterations)
RESUME_ARGS = (
    WORKERS + "--total-timesteps 400 --eval-freq 1 --seed 5 --anneal-lr --mean-l2-growth 100".split()
)  # the pull's coefficient: 0.01 + 100 * steps / 1e6
# runs that the tests stop long before their end; no evaluation after the first
LONG_ARGS = WORKERS + ["--total-timesteps", "100000", "--eval-freq", "1000", "--seed", "7"]
ITER_LINE = re.compile(r"^iter (\d+)/(\d+) \| step (\d+)", re.M)
RESUME_LINE = re.compile(r"^resume with: python ppo\.py --resume (runs/[^/\s]+/last_ckpt\.pt)$", re.M)


# -------------------------------------------------------------------------------------------------------- live runs
# Live runs (ones the tests signal or whose workers they kill) go through `LiveRun`: ppo.py in its own session, so
# that os.killpg reaches it and its env workers the way a terminal's Ctrl-C does; stdout/stderr go to files the tests
# poll; every descendant process seen while it runs is remembered, so that the tests can tell that none outlived it,
# and killed (SIGCONT + SIGKILL) in a finally block so that nothing leaks even when a test fails.
class LiveRun:
    """`python ppo.py *args` (or `launcher` + ppo.py + args) in cwd, in a new session (its pid is its process group
    id)."""

    def __init__(self, args, cwd: Path, launcher=(sys.executable, "-u")):
        self.cwd = Path(cwd)
        self.cwd.mkdir(parents=True, exist_ok=True)
        self.out_path, self.err_path = self.cwd / "ppo.stdout", self.cwd / "ppo.stderr"
        env = dict(os.environ)
        env.pop("CUDA_VISIBLE_DEVICES", None)
        self.start = time.time()
        with open(self.out_path, "w") as out, open(self.err_path, "w") as err:
            self.proc = subprocess.Popen(
                [*launcher, str(PPO_PATH), *map(str, args)],
                cwd=self.cwd,
                env=env,
                stdout=out,
                stderr=err,
                start_new_session=True,
            )
        self.seen: dict[int, psutil.Process] = {}  # every descendant seen while the run was alive
        self.main = psutil.Process(self.proc.pid)

    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def describe(self) -> str:
        return f"--- stdout (tail) ---\n{self.stdout()[-3000:]}\n--- stderr (tail) ---\n{self.stderr()[-3000:]}"

    def record_descendants(self) -> list[psutil.Process]:
        try:
            kids = self.main.children(recursive=True)
        except psutil.Error:
            return []
        for k in kids:
            self.seen.setdefault(k.pid, k)  # psutil.Process remembers the create time: pid reuse is detected
        return kids

    def wait_for(self, pattern: str, timeout: float):
        deadline = time.time() + timeout
        while pattern not in self.stdout():
            assert self.proc.poll() is None, (
                f"ppo.py exited (rc={self.proc.returncode}) before {pattern!r}\n{self.describe()}"
            )
            assert time.time() < deadline, f"no {pattern!r} within {timeout}s\n{self.describe()}"
            self.record_descendants()
            time.sleep(0.05)
        self.record_descendants()

    def fork_servers(self, kids: list[psutil.Process]) -> list[psutil.Process]:
        """The multiprocessing fork servers among `kids` (children of the main process); a process that has exited or
        become a zombie since it was listed is none."""
        servers = []
        for k in kids:
            try:
                if k.ppid() == self.proc.pid and "multiprocessing.forkserver" in " ".join(k.cmdline()):
                    servers.append(k)
            except psutil.Error:  # gone, or a zombie whose command line cannot be read
                pass
        return servers

    def env_workers_started(self) -> bool:
        """Whether the fork server has forked any env worker yet."""
        kids = self.record_descendants()
        servers = {k.pid for k in self.fork_servers(kids)}
        for k in kids:
            try:
                if k.ppid() in servers:
                    return True
            except psutil.Error:
                pass
        return False

    def env_workers(self) -> list[psutil.Process]:
        """The env worker processes: children of the forkserver server (itself a child of the main process)."""
        kids = self.record_descendants()
        servers = self.fork_servers(kids)
        assert len(servers) == 1, [(k.pid, k.ppid(), k.cmdline()) for k in kids]
        return [k for k in kids if k.ppid() == servers[0].pid]

    def finish(self, timeout: float) -> Result:
        """Waits for the exit (recording descendants meanwhile); on timeout the group is killed and the test fails."""
        deadline = time.time() + timeout
        while self.proc.poll() is None:
            if time.time() > deadline:
                self.kill_all()
                pytest.fail(f"ppo.py did not exit within {timeout}s\n{self.describe()}")
            self.record_descendants()
            time.sleep(0.05)
        self.exit_time = time.time()
        return Result(self.proc.returncode, self.stdout(), self.stderr(), time.time() - self.start, self.cwd)

    def survivors(self, grace: float = 15.0) -> list[str]:
        """Descendants seen while running that are still alive (not gone, not a zombie) `grace` s after the exit."""
        deadline = time.time() + grace
        while True:
            alive = []
            for pid, p in self.seen.items():
                try:
                    if p.is_running() and p.status() != psutil.STATUS_ZOMBIE:
                        alive.append(f"pid {pid} ({p.status()}): {' '.join(p.cmdline())[:120]}")
                except psutil.Error:
                    pass
            if not alive or time.time() > deadline:
                return alive
            time.sleep(0.2)

    def kill_all(self):
        for p in [*self.seen.values(), self.main]:
            try:
                if p.is_running():
                    p.send_signal(signal.SIGCONT)
                    p.kill()
            except psutil.Error:
                pass
        if self.proc.poll() is None:  # while the main process lives, its pid is surely still our process group's id
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            pass


class Stopped:
    """What a signalled/failed live run left behind."""

    def __init__(self, live: LiveRun, result: Result, survivors: list[str], workers_seen: int):
        self.result, self.survivors, self.workers_seen, self.cwd = result, survivors, workers_seen, live.cwd
        self.exit_time = live.exit_time
        self.run_dir = single_run_dir(live.cwd)
        # what the stop left, before a session fixture (resumed_b) goes on in the same directory
        self.files = sorted(p.name for p in self.run_dir.iterdir())
        iters = [int(m.group(1)) for m in ITER_LINE.finditer(result.stdout)]
        self.completed = max(iters) if iters else 0  # iterations whose "iter" line was printed
        self.last_ckpt_path = self.run_dir / "last_ckpt.pt"
        self.last_ckpt = torch.load(self.last_ckpt_path, weights_only=True) if self.last_ckpt_path.is_file() else None


def stopped_run(cwd: Path, args, action, timeout=90) -> Stopped:
    """Starts a live run, lets `action(live)` signal it or its workers (it returns the number of workers it saw), waits
    for the exit and looks at what is left."""
    live = LiveRun(args, cwd)
    try:
        workers = action(live)
        result = live.finish(timeout)
        survivors = live.survivors()
        return Stopped(live, result, survivors, workers)
    finally:
        live.kill_all()


def num_worker_processes(live: LiveRun) -> list[psutil.Process]:
    """The run's 2 env worker processes (WORKERS' --env-workers 2)."""
    workers = live.env_workers()
    assert len(workers) == 2, f"expected 2 env workers, found {[(w.pid, w.cmdline()) for w in workers]}"
    return workers


def assert_clean_stop(stopped: Stopped, rc: int, *fragments):
    result = stopped.result
    assert result.returncode == rc, result.describe()
    assert "Traceback" not in result.stderr, result.describe()
    for fragment in fragments:
        assert fragment in result.stderr, f"{fragment!r} not in stderr\n{result.describe()}"
    m = RESUME_LINE.search(result.stderr)
    assert m, f"no 'resume with: python ppo.py --resume runs/<run>/last_ckpt.pt' line\n{result.describe()}"
    assert stopped.cwd / m.group(1) == stopped.last_ckpt_path
    assert stopped.last_ckpt is not None, f"no {stopped.last_ckpt_path}"
    assert not list(stopped.run_dir.glob("*.tmp"))


def assert_no_survivors(stopped: Stopped):
    assert stopped.workers_seen == 2, "the env workers were never seen: the survivor check would be vacuous"
    assert len(stopped.survivors) == 0, f"processes outlived ppo.py: {stopped.survivors}"


def copy_run(src_run_dir: Path, cwd: Path) -> Path:
    """A private copy of a fixture's run directory under cwd/runs/, so that resuming it leaves the original alone."""
    dest = cwd / "runs" / src_run_dir.name
    shutil.copytree(src_run_dir, dest)
    return dest


@pytest.fixture(scope="session")
def run_a(tmp_path_factory):
    """A: 4 uninterrupted iterations."""
    cwd = tmp_path_factory.mktemp("run_a")
    result = run_ppo(RESUME_ARGS, cwd, timeout=240)
    assert result.returncode == 0, result.describe()
    return result, single_run_dir(cwd)


@pytest.fixture(scope="session")
def interrupted_b(tmp_path_factory) -> Stopped:
    """B: A's command, interrupted by a SIGINT to its whole process group (a terminal's Ctrl-C) once "iter 2/" shows."""

    def ctrl_c(live: LiveRun):
        live.wait_for("iter 2/", timeout=180)
        workers = num_worker_processes(live)
        os.killpg(live.proc.pid, signal.SIGINT)
        return len(workers)

    return stopped_run(tmp_path_factory.mktemp("run_b"), RESUME_ARGS, ctrl_c)


@pytest.fixture(scope="session")
def resumed_b(interrupted_b):
    """B resumed with the command its stderr printed (minus the `python ppo.py`), in the same cwd."""
    assert interrupted_b.completed < 4, "B was stopped after its last iteration: nothing left to resume"
    events_before = sorted(p.name for p in interrupted_b.run_dir.glob("events.out.tfevents.*"))
    rel = RESUME_LINE.search(interrupted_b.result.stderr).group(1)
    result = run_ppo(["--resume", rel], interrupted_b.cwd, timeout=240)
    assert result.returncode == 0, result.describe()
    return result, events_before


@pytest.fixture(scope="session")
def extended_then_sigterm(tmp_path_factory, run_a) -> Stopped:
    """A copy of the finished A resumed with a larger --total-timesteps, then SIGTERM to the main process only."""
    cwd = tmp_path_factory.mktemp("extended")
    copy_run(run_a[1], cwd)
    args = ["--resume", f"runs/{run_a[1].name}/final_ckpt.pt", "--total-timesteps", "100000"]

    def sigterm(live: LiveRun):
        live.wait_for("iter 6/", timeout=180)  # after the evaluation at iteration 6's start
        workers = num_worker_processes(live)
        live.proc.send_signal(signal.SIGTERM)
        return len(workers)

    return stopped_run(cwd, args, sigterm)


def assert_user_error(result: Result, *fragments) -> str:
    """A user mistake: non-zero exit, no traceback, and a last stderr line "error: ..." holding every fragment."""
    assert result.returncode != 0, result.describe()
    assert "Traceback" not in result.stderr, result.describe()
    last = result.last_stderr_line()
    assert last.startswith("error:"), result.describe()
    for fragment in fragments:
        assert fragment in last, f"{fragment!r} not in the error line {last!r}"
    return last
