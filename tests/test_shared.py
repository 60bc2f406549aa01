"""What b3c_coda.py and omiga_coda.py promise alike: the pieces both files carry are the same code, and a
run stopped at a checkpoint and resumed gives the same numbers as one that was never stopped."""

import csv
import inspect
import os
import subprocess
import sys

import pytest

import b3c_coda
import omiga_coda

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("name", ["Communication", "soft_update", "evaluate", "choose_device", "save_atomic",
                                  "keep_log_rows_up_to", "save_model", "load_model", "benchmark"])
def test_pieces_in_both_files_are_the_same_code(name):
    assert inspect.getsource(getattr(b3c_coda, name)) == inspect.getsource(getattr(omiga_coda, name))


@pytest.mark.parametrize("script, loss", [("b3c_coda.py", "critic_loss"), ("omiga_coda.py", "q_loss")])
def test_resumed_run_equals_uninterrupted_run(tiny_hck1, tmp_path, script, loss):
    def train(run_name, *extra):
        result = subprocess.run(
            [sys.executable, os.path.join(ROOT, script), "--task", "hc-k1", "--dataset", tiny_hck1, "--log-every", "20",
             "--eval-every", "40", "--eval-episodes", "1", "--hidden", "32", "--threads", "1", "--run-name", run_name,
             *extra], cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, result.stderr
        with open(tmp_path / "runs" / run_name / "metrics.csv") as f:
            return [{k: v for k, v in row.items() if k not in ("seconds", "iterations_per_second")}
                    for row in csv.DictReader(f)]

    uninterrupted = train("straight", "--iterations", "80")
    train("stopped", "--iterations", "40")
    resumed = train("stopped", "--iterations", "80", "--resume")
    assert [row["iteration"] for row in resumed] == ["20", "40", "60", "80"]
    assert resumed == uninterrupted and float(resumed[-1][loss]) > 0
