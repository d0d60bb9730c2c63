"""A run stopped from outside: Ctrl-C (SIGINT to the process group), SIGTERM to the main process or to every process,
a signal during start-up or delivered twice; and a run whose env worker is killed, hangs, or whose idle eval worker
dies. Each stops with one line, the exit code of its cause, a last_ckpt.pt to resume from and no process left behind.
Real PushCube-v1 CPU runs with 2 env workers (conftest.py's LiveRun); the stopped runs shared with test_checkpoints.py
are session fixtures in conftest.py."""

from __future__ import annotations

import os
import signal
import time

import pytest
from conftest import (
    BATCH,
    LONG_ARGS,
    LiveRun,
    assert_clean_stop,
    assert_no_survivors,
    num_worker_processes,
    run_dirs,
    stopped_run,
)


# -------------------------------------------------------------------------------------------------------- signals
@pytest.mark.slow
def test_sigint_to_the_process_group_stops_after_the_iteration(interrupted_b):
    assert_clean_stop(interrupted_b, 130, "stopped by SIGINT")
    assert "SIGINT: stopping after this iteration" in interrupted_b.result.stdout
    ckpt = interrupted_b.last_ckpt
    assert interrupted_b.completed >= 2
    assert ckpt["iteration"] == interrupted_b.completed, "last_ckpt.pt is not the last completed iteration"
    assert ckpt["global_step"] == ckpt["iteration"] * BATCH
    assert f"saved the last completed iteration ({interrupted_b.completed})" in interrupted_b.result.stderr
    assert "final_ckpt.pt" not in interrupted_b.files


@pytest.mark.slow
def test_sigint_leaves_no_env_worker_behind(interrupted_b):
    assert_no_survivors(interrupted_b)


@pytest.mark.slow
def test_sigterm_to_the_main_process_stops_after_the_iteration(extended_then_sigterm):
    stopped = extended_then_sigterm
    assert_clean_stop(stopped, 143, "stopped by SIGTERM")
    assert stopped.completed >= 5
    assert stopped.last_ckpt["iteration"] == stopped.completed
    assert stopped.last_ckpt["global_step"] == stopped.completed * BATCH


@pytest.mark.slow
def test_sigterm_leaves_no_env_worker_behind(extended_then_sigterm):
    assert_no_survivors(extended_then_sigterm)


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


# ---------------------------------------------------------------------------------------------- env workers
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


@pytest.mark.slow
def test_killed_env_worker_stops_with_a_checkpoint(killed_worker):
    stopped, pid, _ = killed_worker
    assert_clean_stop(stopped, 1, "CPU env worker", "died with exit code -9", f"(pid {pid})")
    assert stopped.last_ckpt["iteration"] == stopped.completed >= 2
    assert stopped.last_ckpt["global_step"] == stopped.completed * BATCH
    assert stopped.result.stderr.count("died with exit code") == 1


@pytest.mark.slow
def test_killed_env_worker_exits_promptly_without_survivors(killed_worker):
    stopped, _, seconds = killed_worker
    assert seconds < 30, f"{seconds:.0f}s from the worker's death to ppo.py's exit"
    assert_no_survivors(stopped)


@pytest.fixture(scope="module")
def hung_worker(tmp_path_factory):
    return signal_env_worker(
        tmp_path_factory.mktemp("hung_worker"), LONG_ARGS + ["--env-worker-timeout", "5"], 0, signal.SIGSTOP
    )


@pytest.mark.slow
def test_hung_env_worker_times_out_with_a_checkpoint(hung_worker):
    stopped, pid, _ = hung_worker
    assert_clean_stop(stopped, 1, f"CPU env worker 0 (pid {pid}) did not answer within 5s", "--env-worker-timeout")
    assert stopped.last_ckpt["iteration"] == stopped.completed >= 2
    assert stopped.last_ckpt["global_step"] == stopped.completed * BATCH


@pytest.mark.slow
def test_hung_env_worker_exits_promptly_without_survivors(hung_worker):
    stopped, _, seconds = hung_worker
    assert 5 <= seconds < 40, f"{seconds:.0f}s from the worker's SIGSTOP to ppo.py's exit"
    assert_no_survivors(stopped)


@pytest.mark.slow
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


@pytest.mark.slow
def test_a_stopped_idle_eval_worker_fails_the_next_send_within_the_timeout(tmp_path):
    """A SIGSTOPped worker reads nothing, so the policy sent to it (over a megabyte, more than its pipe holds) would
    wait forever: the send gives up after --env-worker-timeout, as waiting for an answer does."""
    victim = {}

    def stop_an_eval_worker(live: LiveRun):
        live.wait_for("iter 1/", timeout=180)
        workers = sorted(live.env_workers(), key=lambda p: p.create_time())
        assert len(workers) == 4, workers  # 2 training, then 2 eval workers
        victim["pid"] = workers[-1].pid
        workers[-1].suspend()
        return 2

    args = LONG_ARGS + ["--num-eval-envs", "2", "--eval-freq", "3", "--env-worker-timeout", "5"]
    stopped = stopped_run(tmp_path, args, stop_an_eval_worker)
    assert_clean_stop(stopped, 1, f"CPU eval env worker 1 (pid {victim['pid']}) did not answer within 5s")
    assert stopped.completed == 3, "the evaluation before iteration 4 is the first send to the stopped worker"
    assert_no_survivors(stopped)
