"""benchmarks/summarize.py: the figures of the README's learning tables, from a synthetic TensorBoard log with known
wall times."""

from __future__ import annotations

import math
import sys

from conftest import REPO
from torch.utils.tensorboard import SummaryWriter

sys.path.insert(0, str(REPO / "benchmarks"))
import summarize  # noqa: E402

START = 1_700_000_000.0


def write_run(run_dir, evals):
    """evals: (minute, step, success_once, success_at_end), logged at START + minute * 60."""
    writer = SummaryWriter(str(run_dir))
    for minute, step, once, at_end in evals:
        for tag, value in (("eval/success_once", once), ("eval/success_at_end", at_end), ("charts/SPS", 700.0)):
            writer.add_scalar(tag, value, step, walltime=START + minute * 60)
    writer.close()


def test_threshold_hold_and_success_at_end(tmp_path):
    write_run(
        tmp_path,
        [(0, 0, 0.12, 0.0), (5, 200, 0.5, 0.25), (10, 400, 1.0, 0.75), (15, 600, 0.75, 0.5), (20, 800, 1.0, 1.0)],
    )
    s = summarize.summarize(tmp_path, threshold=0.9)
    assert (s["steps_to_threshold"], s["minutes_to_threshold"], s["at_end_at_threshold"]) == (400, 10.0, 0.75)
    assert s["evals_after"] == [0.75, 1.0] and s["mean_after"] == 0.875 and s["at_end_after"] == 0.75
    assert (s["steps"], s["final_success"], s["evals"]) == (800, 1.0, 5)


def test_until_minutes_ignores_what_came_later(tmp_path):
    write_run(tmp_path, [(0, 0, 0.0, 0.0), (10, 400, 1.0, 1.0), (20, 800, 0.5, 0.5), (31, 1200, 1.0, 1.0)])
    s = summarize.summarize(tmp_path, threshold=0.9, until_minutes=30)
    assert s["evals_after"] == [0.5] and s["steps"] == 800 and s["evals"] == 3


def test_a_run_that_never_reaches_the_threshold(tmp_path):
    write_run(tmp_path, [(0, 0, 0.0, 0.0), (10, 400, 0.5, 0.25)])
    s = summarize.summarize(tmp_path, threshold=0.9)
    assert s["steps_to_threshold"] is None and s["evals_after"] == []
    assert math.isnan(s["mean_after"]) and math.isnan(s["at_end_at_threshold"])


def test_a_missing_run_directory_is_one_line(tmp_path):
    import subprocess

    write_run(tmp_path / "real", [(0, 0, 0.5, 0.25)])
    result = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "summarize.py"), str(tmp_path / "real"), str(tmp_path / "gone")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 1 and result.stdout == ""
    assert result.stderr.strip() == (
        f"error: no run directory {tmp_path / 'gone'}; pass runs/<run_name> folders of ppo.py runs"
    ), result.stderr


def test_a_task_without_a_success_test_is_summarised_by_its_return(tmp_path):
    writer = SummaryWriter(str(tmp_path))
    for minute, step, ret in ((0, 0, 120.0), (5, 200, 950.0), (10, 400, 700.0), (15, 600, 990.0)):
        writer.add_scalar("eval/return", ret, step, walltime=START + minute * 60)
        writer.add_scalar("charts/SPS", 700.0, step, walltime=START + minute * 60)
    writer.close()
    s = summarize.summarize(tmp_path, threshold=900, metric="return")
    assert (s["steps_to_threshold"], s["minutes_to_threshold"]) == (200, 5.0)
    assert s["evals_after"] == [700.0, 990.0] and s["mean_after"] == 845.0 and math.isnan(s["at_end_after"])
