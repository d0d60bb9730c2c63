"""Robustness of training runs: Ctrl-C/SIGTERM, resume, atomic checkpoints, divergence, dying or hanging env workers
and an unwritable output directory. Real PushCube-v1 CPU runs, each in its own tmp cwd; the expensive runs are
module fixtures shared by several tests.

Live runs (ones the tests signal or whose workers they kill) go through `LiveRun`: ppo.py in its own session, so
that os.killpg reaches it and its env workers the way a terminal's Ctrl-C does; stdout/stderr go to files the tests
poll; every descendant process seen while it runs is remembered, so that the tests can tell that none outlived it,
and killed (SIGCONT + SIGKILL) in a finally block so that nothing leaks even when a test fails.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import psutil
import pytest
import torch

from conftest import PPO_PATH, Result, assert_user_error, read_scalars, run_dirs, run_ppo, single_run_dir

BASE = ["--env-id", "PushCube-v1", "--sim-backend", "cpu", "--num-eval-envs", "1", "--num-steps", "50",
        "--num-minibatches", "2", "--no-capture-video"]
WORKERS = BASE + ["--num-envs", "2", "--env-workers", "2"]  # one env worker process per env: the EnvWorkerPool path
BATCH = 100  # 2 envs * 50 steps
# A and B of the resume tests: 4 iterations, a checkpoint before each (ckpt_<k+1>.pt holds k completed iterations)
RESUME_ARGS = WORKERS + ["--total-timesteps", "400", "--eval-freq", "1", "--seed", "5", "--anneal-lr",
                         "--mean-l2-growth", "100"]  # the pull's coefficient: 0.01 + 100 * steps / 1e6
# runs that the tests stop long before their end; no evaluation after the first
LONG_ARGS = WORKERS + ["--total-timesteps", "100000", "--eval-freq", "1000", "--seed", "7"]
ITER_LINE = re.compile(r"^iter (\d+)/(\d+) \| step (\d+)", re.M)
RESUME_LINE = re.compile(r"^resume with: python ppo\.py --resume (runs/[^/\s]+/last_ckpt\.pt)$", re.M)


# ------------------------------------------------------------------------------------------------------------ helpers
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
            self.proc = subprocess.Popen([*launcher, str(PPO_PATH), *map(str, args)], cwd=self.cwd, env=env,
                                         stdout=out, stderr=err, start_new_session=True)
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
            assert self.proc.poll() is None, f"ppo.py exited (rc={self.proc.returncode}) before {pattern!r}\n{self.describe()}"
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
        iters = [int(m.group(1)) for m in ITER_LINE.finditer(result.stdout)]
        self.completed = max(iters) if iters else 0  # iterations whose "iter" line was printed
        self.last_ckpt_path = self.run_dir / "last_ckpt.pt"
        self.last_ckpt = (torch.load(self.last_ckpt_path, weights_only=True) if self.last_ckpt_path.is_file() else None)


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


def num_worker_processes(live: LiveRun) -> int:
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


def raw_scalar_steps(run_dir: Path, tag: str) -> list[int]:
    """The steps of `tag` in all event files of run_dir, in file order, WITHOUT TensorBoard's purging of restarts."""
    from tensorboard.backend.event_processing.event_file_loader import LegacyEventFileLoader

    steps = []
    for path in sorted(run_dir.glob("events.out.tfevents.*")):
        for event in LegacyEventFileLoader(str(path)).Load():
            steps += [event.step for v in event.summary.value if v.tag == tag]
    return steps


def session_starts(path: Path) -> list[int]:
    """Steps of the SessionLog.START events (SummaryWriter's purge_step) in one event file."""
    from tensorboard.backend.event_processing.event_file_loader import LegacyEventFileLoader
    from tensorboard.compat.proto.event_pb2 import SessionLog

    return [e.step for e in LegacyEventFileLoader(str(path)).Load()
            if e.HasField("session_log") and e.session_log.status == SessionLog.START]


def adam_steps(ckpt) -> set[float]:
    return {float(s["step"]) for s in ckpt["optimizer"]["state"].values()}


def assert_same_tensors(a: dict, b: dict):
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"tensors differ: {different}"


def copy_run(src_run_dir: Path, cwd: Path) -> Path:
    """A private copy of a fixture's run directory under cwd/runs/, so that resuming it leaves the original alone."""
    dest = cwd / "runs" / src_run_dir.name
    shutil.copytree(src_run_dir, dest)
    return dest


# ------------------------------------------------------------------------------------------------- the shared runs
@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    """A: 4 uninterrupted iterations."""
    cwd = tmp_path_factory.mktemp("run_a")
    result = run_ppo(RESUME_ARGS, cwd, timeout=240)
    assert result.returncode == 0, result.describe()
    return result, single_run_dir(cwd)


@pytest.fixture(scope="module")
def interrupted_b(tmp_path_factory) -> Stopped:
    """B: A's command, interrupted by a SIGINT to its whole process group (a terminal's Ctrl-C) once "iter 2/" shows."""

    def ctrl_c(live: LiveRun):
        live.wait_for("iter 2/", timeout=180)
        workers = num_worker_processes(live)
        os.killpg(live.proc.pid, signal.SIGINT)
        return len(workers)

    return stopped_run(tmp_path_factory.mktemp("run_b"), RESUME_ARGS, ctrl_c)


@pytest.fixture(scope="module")
def resumed_b(interrupted_b):
    """B resumed with the command its stderr printed (minus the `python ppo.py`), in the same cwd."""
    assert interrupted_b.completed < 4, "B was stopped after its last iteration: nothing left to resume"
    events_before = sorted(p.name for p in interrupted_b.run_dir.glob("events.out.tfevents.*"))
    rel = RESUME_LINE.search(interrupted_b.result.stderr).group(1)
    result = run_ppo(["--resume", rel], interrupted_b.cwd, timeout=240)
    assert result.returncode == 0, result.describe()
    return result, events_before


@pytest.fixture(scope="module")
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


# ---------------------------------------------------------------------------------------------------- 1. interruption
def test_sigint_to_the_process_group_stops_after_the_iteration(interrupted_b):
    assert_clean_stop(interrupted_b, 130, "stopped by SIGINT")
    assert "SIGINT: stopping after this iteration" in interrupted_b.result.stdout
    ckpt = interrupted_b.last_ckpt
    assert interrupted_b.completed >= 2
    assert ckpt["iteration"] == interrupted_b.completed, "last_ckpt.pt is not the last completed iteration"
    assert ckpt["global_step"] == ckpt["iteration"] * BATCH
    assert f"saved the last completed iteration ({interrupted_b.completed})" in interrupted_b.result.stderr
    assert not (interrupted_b.run_dir / "final_ckpt.pt").exists()


def test_sigint_leaves_no_env_worker_behind(interrupted_b):
    assert_no_survivors(interrupted_b)


def test_sigterm_to_the_main_process_stops_after_the_iteration(extended_then_sigterm):
    stopped = extended_then_sigterm
    assert_clean_stop(stopped, 143, "stopped by SIGTERM")
    assert stopped.completed >= 5
    assert stopped.last_ckpt["iteration"] == stopped.completed
    assert stopped.last_ckpt["global_step"] == stopped.completed * BATCH


def test_sigterm_leaves_no_env_worker_behind(extended_then_sigterm):
    assert_no_survivors(extended_then_sigterm)


def test_sigterm_to_the_process_group_stops_after_the_iteration(tmp_path):
    """SIGTERM to every process of the run, as Slurm sends at preemption and `timeout` does: the env workers ignore it
    (the trainer stops them), so the iteration in flight completes and is saved, and nothing outlives the run."""

    def sigterm_all(live: LiveRun):
        live.wait_for("iter 2/", timeout=180)
        workers = num_worker_processes(live)
        os.killpg(live.proc.pid, signal.SIGTERM)
        return len(workers)

    stopped = stopped_run(tmp_path, LONG_ARGS, sigterm_all)
    assert_clean_stop(stopped, 143, "stopped by SIGTERM")
    assert stopped.completed >= 2 and stopped.last_ckpt["iteration"] == stopped.completed
    assert_no_survivors(stopped)


def test_ctrl_c_during_the_checks_before_the_envs_stops_cleanly(tmp_path):
    """Ctrl-C while check_task imports ManiSkill (SAPIEN's library is loading) or check_vulkan probes the device."""
    live = LiveRun(LONG_ARGS, tmp_path)
    try:
        deadline = time.time() + 120
        while not any("sapien" in m.path for m in live.main.memory_maps()):
            assert live.proc.poll() is None and time.time() < deadline, live.describe()
            time.sleep(0.02)
        assert not live.env_workers_started(), "too late: the checks are over"
        os.killpg(live.proc.pid, signal.SIGINT)
        result = live.finish(60)
        assert result.returncode == 130, result.describe()
        assert "Traceback" not in result.stderr, result.describe()
        assert result.last_stderr_line().startswith("error: interrupted"), result.describe()
        assert not run_dirs(tmp_path) or not any(run_dirs(tmp_path)[0].iterdir()), "nothing may be written"
    finally:
        live.kill_all()


def test_ctrl_c_while_the_env_workers_start_stops_the_run(tmp_path):
    live = LiveRun(LONG_ARGS, tmp_path)
    try:
        deadline = time.time() + 180
        while not live.env_workers_started():  # they take seconds to build their envs: Ctrl-C while they do
            assert live.proc.poll() is None and "run runs/" not in live.stdout(), live.describe()
            assert time.time() < deadline, live.describe()
            time.sleep(0.05)
        os.killpg(live.proc.pid, signal.SIGINT)
        # On a loaded machine the trainer may get past start-up before the signal lands; then it must stop after its
        # first iteration instead. Either way an ignored Ctrl-C would keep it training for minutes.
        deadline = time.time() + 60
        while live.proc.poll() is None and time.time() < deadline:
            live.record_descendants()
            time.sleep(0.05)
        assert live.proc.poll() is not None, "the Ctrl-C was ignored: still running 60 s later\n" + live.describe()
        result = live.finish(30)
        assert result.returncode == 130, result.describe()
        assert "Traceback" not in result.stderr, result.describe()
        last = result.last_stderr_line()
        if "run runs/" in result.stdout:  # it had started training: the normal stop after an iteration
            assert "stopped by SIGINT" in result.stderr and last.startswith("resume with:"), result.describe()
        else:
            assert last.startswith("error: interrupted"), result.describe()
        assert "second time" not in last, f"the first Ctrl-C is reported as a second one: {last!r}"
        assert not live.survivors(), live.survivors()
    finally:
        live.kill_all()


def test_a_signal_delivered_twice_at_once_asks_for_one_stop_and_a_later_one_stops_at_once(capsys):
    """`timeout -s INT` signals the process and then its process group: one SIGINT, arriving twice within microseconds,
    which once lost a 20-minute run's last checkpoint to "stopped at once"."""
    import ppo

    with ppo.StopSignals() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)  # its handler has run for the first by now
        assert stop.signum == signal.SIGINT
        time.sleep(ppo.REPEAT_AFTER_S)
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)  # the handler runs here at the latest
    assert capsys.readouterr().out.count("SIGINT: stopping after this iteration") == 1


# ---------------------------------------------------------------------------------------------------------- 2. resume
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


def test_resume_continues_the_optimizer(interrupted_b, resumed_b):
    last = interrupted_b.last_ckpt
    final = torch.load(interrupted_b.run_dir / "final_ckpt.pt", weights_only=True)
    (last_step,), (final_step,) = adam_steps(last), adam_steps(final)
    assert last_step > 0
    # target_kl may stop an update early, so only the direction is certain: the resumed updates add to the count
    assert final_step > last_step, (last_step, final_step)
    assert not torch.equal(final["agent"]["critic.0.weight"], last["agent"]["critic.0.weight"])


def test_interrupted_run_matches_the_uninterrupted_one_up_to_the_interruption(run_a, interrupted_b):
    """Same seed, CPU: B's state after k iterations equals A's (A's ckpt_<k+1>.pt holds k completed iterations)."""
    k = interrupted_b.completed
    a_ckpt = torch.load(run_a[1] / f"ckpt_{k + 1}.pt", weights_only=True)
    b_ckpt = interrupted_b.last_ckpt
    assert (a_ckpt["iteration"], a_ckpt["global_step"]) == (b_ckpt["iteration"], b_ckpt["global_step"]) == (k, k * BATCH)
    assert_same_tensors(a_ckpt["agent"], b_ckpt["agent"])
    assert adam_steps(a_ckpt) == adam_steps(b_ckpt)
    for i, state in a_ckpt["optimizer"]["state"].items():
        assert_same_tensors(state, b_ckpt["optimizer"]["state"][i])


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
    state = ppo.rng_state() | dict(cuda=[torch.full((16,), 1, dtype=torch.uint8), torch.full((16,), 2, dtype=torch.uint8)])
    ppo.set_rng_state(state)  # saved on 2 GPUs, resumed on 1
    assert [(device, int(s[0])) for device, s in calls] == [(0, 1)]
    assert torch.equal(torch.get_rng_state(), state["torch"])


def test_resumed_tensorboard_curves_have_no_duplicate_steps(interrupted_b, resumed_b):
    _, events_before = resumed_b
    files = sorted(interrupted_b.run_dir.glob("events.out.tfevents.*"))
    assert len(files) == len(events_before) + 1 == 2, files  # the resumed run appended one event file
    # the resumed writer purges whatever the interrupted run logged after the checkpoint's step
    assert session_starts(files[-1]) == [interrupted_b.completed * BATCH + 1]
    expected = [BATCH * i for i in range(1, 5)]
    for tag in ("losses/value_loss", "losses/policy_loss", "charts/learning_rate"):
        assert raw_scalar_steps(interrupted_b.run_dir, tag) == expected, tag  # even before TensorBoard's purging
        assert [s for s, _ in read_scalars(interrupted_b.run_dir)[tag]] == expected, tag
    eval_steps = [s for s, _ in read_scalars(interrupted_b.run_dir)["eval/success_once"]]
    assert eval_steps == [0, 100, 200, 300, 400]  # before each iteration (--eval-freq 1) and the final one


def test_resumed_run_continues_the_lr_and_pull_schedules(run_a, interrupted_b, resumed_b):
    a, b = read_scalars(run_a[1]), read_scalars(interrupted_b.run_dir)
    assert b["charts/learning_rate"] == a["charts/learning_rate"]  # exact: the annealed LR depends only on the step
    assert [v for _, v in a["charts/learning_rate"]] == pytest.approx([3e-4 * (1 - i / 4) for i in range(4)], rel=1e-6)
    assert b["charts/mean_l2_coef"] == a["charts/mean_l2_coef"]  # the pull grows with the step, resumed or not
    assert [v for _, v in a["charts/mean_l2_coef"]] == pytest.approx([0.01 + 0.01 * i for i in range(4)], rel=1e-6)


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
    assert raw_scalar_steps(stopped.run_dir, "losses/value_loss") == value_loss


def test_resume_of_a_finished_run_logs_each_eval_step_once(extended_then_sigterm):
    # final_ckpt.pt was written right after the evaluation at step 400, so the resumed run does not repeat it, and
    # evaluates again at every iteration after (--eval-freq 1): at least at step 500, iteration 6's start
    stopped = extended_then_sigterm
    steps = [s for s, _ in read_scalars(stopped.run_dir)["eval/success_once"]]
    assert steps[:6] == [0, 100, 200, 300, 400, 500], f"eval steps: {steps}"
    assert steps == [BATCH * i for i in range(len(steps))], f"eval steps: {steps}"
    assert (stopped.run_dir / "ckpt_6.pt").exists()


def test_resume_of_a_finished_run_with_the_same_total_fails_fast(tmp_path, run_a):
    copy_run(run_a[1], tmp_path)
    rel = f"runs/{run_a[1].name}/final_ckpt.pt"
    result = run_ppo(["--resume", rel], tmp_path, timeout=120, python_flags=("-X", "importtime"))
    assert_user_error(result, rel, "already trained 400 of --total-timesteps 400 steps", "--total-timesteps")
    imported = {line.rsplit("|", 1)[1].strip() for line in result.stderr.splitlines()
                if line.startswith("import time:") and "|" in line}
    assert "torch" in imported, "no -X importtime output: the fail-fast check below would be vacuous"
    assert not {m for m in imported if m.startswith(("mani_skill", "sapien"))}, "ManiSkill was loaded before failing"
    assert len(list((tmp_path / "runs" / run_a[1].name).glob("events.out.tfevents.*"))) == 1


@pytest.fixture(scope="module", params=[4, 1], ids=["larger_batch", "smaller_batch"])
def resized(request, tmp_path_factory, run_a):
    """A copy of the finished A (4 iterations of 100 steps) resumed with --num-envs 4 (batches of 200) to 1000 steps,
    or with --num-envs 1 (batches of 50) to 500 steps."""
    num_envs = request.param
    total = 1000 if num_envs == 4 else 500
    cwd = tmp_path_factory.mktemp(f"resized_{num_envs}")
    run_dir = copy_run(run_a[1], cwd)
    before = {p.name: p.read_bytes() for p in run_dir.glob("ckpt_*.pt")}
    result = run_ppo(["--resume", f"runs/{run_dir.name}/final_ckpt.pt", "--num-envs", num_envs,
                      "--total-timesteps", total], cwd, timeout=240)
    assert result.returncode == 0, result.describe()
    return SimpleNamespace(result=result, run_dir=run_dir, before=before, batch=50 * num_envs, total=total)


def test_resume_with_another_batch_size_trains_to_the_total_as_a_fresh_run_would(resized):
    lines = [m.groups() for m in ITER_LINE.finditer(resized.result.stdout)]
    steps = list(range(400 + resized.batch, resized.total + 1, resized.batch))
    last = 4 + len(steps)
    assert lines == [(str(i), str(last), str(s)) for i, s in zip(range(5, last + 1), steps)], resized.result.stdout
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


def test_resume_with_another_batch_size_writes_new_checkpoints_only(resized):
    names = {p.name for p in resized.run_dir.glob("ckpt_*.pt")}
    last = 4 + (resized.total - 400) // resized.batch
    assert names == set(resized.before) | {f"ckpt_{i}.pt" for i in range(6, last + 1)}  # --eval-freq 1
    for name, data in resized.before.items():
        assert (resized.run_dir / name).read_bytes() == data, f"{name} was overwritten"
    for i in range(6, last + 1):
        assert torch.load(resized.run_dir / f"ckpt_{i}.pt", weights_only=True)["iteration"] == i - 1


def test_resume_overrides_with_every_flag_given_even_at_its_default_value():
    import ppo

    saved = ppo.Args(total_timesteps=400, anneal_lr=True, seed=5, num_envs=2)
    ckpt = dict(args=dataclasses.asdict(saved), iteration=4)
    argv = ["--resume", "runs/x/final_ckpt.pt", "--total-timesteps", "10000000", "--no-anneal-lr", "--seed=1"]
    cli = ppo.Args(resume="runs/x/final_ckpt.pt", total_timesteps=10_000_000, anneal_lr=False, seed=1)
    assert ppo.flags_given(argv) == {"resume", "total_timesteps", "anneal_lr", "seed"}
    args = ppo.resumed_args(cli, ppo.flags_given(argv), ckpt, "runs/x/final_ckpt.pt")
    assert (args.total_timesteps, args.anneal_lr, args.seed) == (10_000_000, False, 1)
    assert args.num_envs == 2, "a flag not given keeps the checkpoint's value"
    assert args.resume == "runs/x/final_ckpt.pt" and args.checkpoint is None


def test_resuming_a_checkpoint_from_before_the_mean_l2_penalty_keeps_it_off():
    import ppo

    saved = dataclasses.asdict(ppo.Args(total_timesteps=400, num_envs=2))
    del saved["mean_l2_coef"]  # as written by ppo.py before the flag existed
    cli = ppo.Args(resume="runs/x/final_ckpt.pt")
    args = ppo.resumed_args(cli, {"resume"}, dict(args=saved, iteration=4), "runs/x/final_ckpt.pt")
    args, _ = ppo.resolve_args(args, cuda_available=False, given=frozenset(f.name for f in dataclasses.fields(ppo.Args)))
    assert args.mean_l2_coef == 0.0, "the CPU preset's penalty would change the resumed run's loss"


# --------------------------------------------------------------------------------------------------- 3. atomic writes
def test_no_tmp_files_remain(run_a, interrupted_b, resumed_b, extended_then_sigterm):
    for run_dir in (run_a[1], interrupted_b.run_dir, extended_then_sigterm.run_dir):
        assert list(run_dir.glob("*.pt")), run_dir
        assert not list(run_dir.rglob("*.tmp")), run_dir


@pytest.fixture(scope="module")
def truncated_ckpt(tmp_path_factory, run_a):
    """A copy of A's run directory whose final_ckpt.pt is cut to half its size."""
    cwd = tmp_path_factory.mktemp("truncated")
    run_dir = copy_run(run_a[1], cwd)
    path = run_dir / "final_ckpt.pt"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return cwd, f"runs/{run_dir.name}/final_ckpt.pt"


@pytest.mark.parametrize("flag", ["--checkpoint", "--resume"])
def test_truncated_checkpoint_is_a_one_line_error(truncated_ckpt, flag):
    cwd, rel = truncated_ckpt
    extra = WORKERS + ["--total-timesteps", "100"] if flag == "--checkpoint" else ["--total-timesteps", "1000"]
    result = run_ppo([*extra, flag, rel], cwd, timeout=120)
    assert_user_error(result, f"checkpoint {rel} cannot be read", "truncated")
    assert len(run_dirs(cwd)) == 1, "a run directory was made for a run that cannot start"


# ------------------------------------------------------------------------------------------------------ 4. divergence
def assert_diverged_cleanly(result: Result, run_dir: Path, what: str):
    assert result.returncode != 0, result.describe()
    assert "Traceback" not in result.stderr, result.describe()
    last = result.last_stderr_line()
    assert last.startswith(f"error: training diverged in iteration 1: the {what}"), result.describe()
    ckpt_1 = run_dir / "ckpt_1.pt"
    assert f"last good checkpoint: {ckpt_1.relative_to(result.cwd)}" in last, last
    assert sorted(p.name for p in run_dir.glob("*.pt")) == ["ckpt_1.pt"]  # no final_ckpt.pt / last_ckpt.pt
    assert not list(run_dir.glob("*.tmp"))
    ckpt = torch.load(ckpt_1, weights_only=True)
    assert ckpt["iteration"] == 0
    assert all(torch.isfinite(v).all() for v in ckpt["agent"].values())
    assert "iter 1/" not in result.stdout  # the diverged iteration was not reported as done


# The divergence runs use one in-process env (--num-envs 1): the check does not depend on the env path, and it is the
# cheaper startup; how a run with env workers exits is covered by the signal and worker tests.
def test_inf_loss_stops_training_with_the_last_good_checkpoint(tmp_path):
    # the returns of rewards * 1e38 overflow float32: the loss of the first minibatch is inf/NaN
    result = run_ppo(BASE + ["--num-envs", "1", "--total-timesteps", "100", "--reward-scale", "1e38"], tmp_path,
                     timeout=180)
    assert_diverged_cleanly(result, single_run_dir(tmp_path), "loss")


def test_huge_learning_rate_diverges_cleanly(tmp_path):
    # lr 1e30 makes Adam's first steps move the weights by ~1e30: the next minibatch's loss is inf. (The "gradients" and
    # "parameters" flags are hardly reachable from the CLI: the next minibatch's loss overflows first.)
    result = run_ppo(BASE + ["--num-envs", "1", "--total-timesteps", "100", "--learning-rate", "1e30"], tmp_path,
                     timeout=180)
    assert_diverged_cleanly(result, single_run_dir(tmp_path), "loss")


# ------------------------------------------------------------------------------------------------ 5. env worker crash
def signal_env_worker(cwd, args, index: int, sig):
    """Sends `sig` to env worker `index` once iteration 2 has begun; returns (Stopped, the worker's pid, seconds from
    the signal to ppo.py's exit). LiveRun.kill_all sends SIGCONT + SIGKILL to leftovers whatever happens."""
    victim = {}

    def send(live: LiveRun):
        live.wait_for("iter 2/", timeout=180)
        workers = num_worker_processes(live)
        victim["pid"], victim["time"] = workers[index].pid, time.time()
        workers[index].send_signal(sig)
        return len(workers)

    stopped = stopped_run(cwd, args, send)
    return stopped, victim["pid"], stopped.exit_time - victim["time"]


@pytest.fixture(scope="module")
def killed_worker(tmp_path_factory):
    return signal_env_worker(tmp_path_factory.mktemp("killed_worker"), LONG_ARGS, 1, signal.SIGKILL)


def test_killed_env_worker_stops_with_a_checkpoint(killed_worker):
    stopped, pid, _ = killed_worker
    assert_clean_stop(stopped, 1, "CPU env worker", "died with exit code -9", f"(pid {pid})")
    assert stopped.last_ckpt["iteration"] == stopped.completed >= 2
    assert stopped.last_ckpt["global_step"] == stopped.completed * BATCH
    assert stopped.result.stderr.count("died with exit code") == 1


def test_killed_env_worker_exits_promptly_without_survivors(killed_worker):
    stopped, _, seconds = killed_worker
    assert seconds < 30, f"{seconds:.0f}s from the worker's death to ppo.py's exit"
    assert_no_survivors(stopped)


@pytest.fixture(scope="module")
def hung_worker(tmp_path_factory):
    return signal_env_worker(tmp_path_factory.mktemp("hung_worker"), LONG_ARGS + ["--env-worker-timeout", "5"], 0,
                             signal.SIGSTOP)


def test_hung_env_worker_times_out_with_a_checkpoint(hung_worker):
    stopped, pid, _ = hung_worker
    assert_clean_stop(stopped, 1, f"CPU env worker 0 (pid {pid}) did not answer within 5s", "--env-worker-timeout")
    assert stopped.last_ckpt["iteration"] == stopped.completed >= 2
    assert stopped.last_ckpt["global_step"] == stopped.completed * BATCH


def test_hung_env_worker_exits_promptly_without_survivors(hung_worker):
    stopped, _, seconds = hung_worker
    assert 5 <= seconds < 40, f"{seconds:.0f}s from the worker's SIGSTOP to ppo.py's exit"
    assert_no_survivors(stopped)


def test_an_eval_worker_that_dies_between_evaluations_stops_the_run_within_an_iteration(tmp_path):
    """The eval envs in 2 workers of their own, idle until the next evaluation (--eval-freq 1000): the OOM killer's
    SIGKILL to one is reported with the training workers' one line and last_ckpt.pt, not at the next evaluation."""
    victim = {}

    def kill_an_eval_worker(live: LiveRun):
        live.wait_for("iter 2/", timeout=180)
        workers = sorted(live.env_workers(), key=lambda p: p.create_time())
        assert len(workers) == 4, workers  # 2 training, then 2 eval workers
        victim["pid"], victim["time"] = workers[-1].pid, time.time()
        workers[-1].kill()
        return 2

    stopped = stopped_run(tmp_path, LONG_ARGS + ["--num-eval-envs", "2"], kill_an_eval_worker)
    assert_clean_stop(stopped, 1, f"CPU eval env worker 1 (pid {victim['pid']}) died with exit code -9")
    assert stopped.exit_time - victim["time"] < 20, "more than an iteration (~1 s) and the checkpoint"
    assert stopped.last_ckpt["iteration"] == stopped.completed >= 2
    assert stopped.survivors == []


# -------------------------------------------------------------------------------------------------- 6. unwritable
def test_runs_being_a_file_fails_fast(tmp_path):
    (tmp_path / "runs").write_text("not a directory")
    result = run_ppo(WORKERS + ["--total-timesteps", "100"], tmp_path, timeout=120)
    assert_user_error(result, "cannot write the run directory", "runs/PushCube-v1__")
    assert "run runs/" not in result.stdout and "iter " not in result.stdout  # no env was built, no training began
    assert (tmp_path / "runs").read_text() == "not a directory"


# A write that fails mid-run (a full disk: /dev/full answers every write with ENOSPC; a quota: RLIMIT_FSIZE) ends the
# run with one line naming the file, the reason and the last good checkpoint.
def test_full_disk_at_a_checkpoint_stops_with_the_last_good_one(tmp_path):
    (tmp_path / "runs" / "full").mkdir(parents=True)  # an empty directory is no earlier run
    (tmp_path / "runs" / "full" / "ckpt_4.pt.tmp").symlink_to("/dev/full")  # where ckpt_4.pt is written first

    def wait_for_workers(live: LiveRun):
        live.wait_for("iter 1/", timeout=180)
        return len(num_worker_processes(live))

    stopped = stopped_run(tmp_path, WORKERS + ["--total-timesteps", "1000", "--eval-freq", "1", "--exp-name", "full"],
                          wait_for_workers)
    last = assert_user_error(stopped.result, "cannot write runs/full/ckpt_4.pt (No space left on device)",
                             "the last good checkpoint is runs/full/ckpt_3.pt")
    assert stopped.result.stderr.strip() == last, stopped.result.describe()
    assert sorted(p.name for p in stopped.run_dir.iterdir() if not p.name.startswith("events.")) == [
        "ckpt_1.pt", "ckpt_2.pt", "ckpt_3.pt"]  # the temporary file is gone, and no partial ckpt_4.pt
    assert torch.load(stopped.run_dir / "ckpt_3.pt", weights_only=True)["iteration"] == 2
    assert_no_survivors(stopped)


def test_full_disk_at_the_eval_json_is_a_one_line_error(run_a, tmp_path):
    run_dir = copy_run(run_a[1], tmp_path)
    (run_dir / "final_ckpt.eval.json.tmp").symlink_to("/dev/full")
    result = run_ppo(BASE + ["--evaluate", "--checkpoint", f"runs/{run_dir.name}/final_ckpt.pt", "--no-save-trajectory"],
                     tmp_path, timeout=120)
    assert_user_error(result, f"cannot write runs/{run_dir.name}/final_ckpt.eval.json (No space left on device)")
    assert not (run_dir / "final_ckpt.eval.json").exists() and not list(run_dir.glob("*.tmp"))


def test_file_size_quota_on_the_tensorboard_events_is_a_one_line_error(tmp_path):
    import resource

    limit = 6000  # bytes: the hyperparameters and a few iterations of scalars fit, the rest does not
    command = [sys.executable, str(PPO_PATH), *BASE, "--num-envs", "1", "--num-steps", "20", "--num-minibatches", "1",
               "--update-epochs", "1", "--total-timesteps", "1000", "--eval-freq", "1000", "--no-save-model",
               "--exp-name", "quota"]
    proc = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=180,
                          preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)))
    result = Result(proc.returncode, proc.stdout, proc.stderr, 0.0, tmp_path)
    events = list((tmp_path / "runs" / "quota").glob("events.out.tfevents.*"))
    assert len(events) == 1 and events[0].stat().st_size == limit, result.describe()
    last = assert_user_error(result, f"cannot write runs/quota/{events[0].name} (File too large)",
                             "the last good checkpoint is none")
    assert result.stderr.strip() == last, result.describe()  # not even the writer thread's traceback
    assert "done:" not in result.stdout
