"""Interruptions as a user makes them: Ctrl-C while a dataset is rolled out or while training, and a disk that fills
during a checkpoint write. Each ends with one line (what happened, the last good checkpoint, the command that
continues), leaves no temporary file, and the command it names continues the run."""

import glob
import os
import signal
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def start(argv, cwd, env=None):
    return subprocess.Popen([sys.executable, *argv], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=os.environ | {"OMP_NUM_THREADS": "1"} | (env or {}))


def wait_for(process, text, stream, seconds=240):
    """Read the process's stream line by line until one holds text."""
    deadline = time.time() + seconds
    for line in getattr(process, stream):
        if text in line:
            return
        assert time.time() < deadline, f"no {text!r} within {seconds} s"
    raise AssertionError(f"the process ended before printing {text!r}")


def leftovers(folder):
    return glob.glob(os.path.join(folder, "**", "*.tmp.*"), recursive=True)


def test_ctrl_c_while_training_names_the_checkpoint_and_the_command_that_continues(tiny_hck1, tmp_path):
    argv = [os.path.join(ROOT, "b3c_coda.py"), "--task", "hc-k1", "--dataset", tiny_hck1, "--hidden", "32",
            "--iterations", "100000", "--log-every", "50", "--eval-every", "100000", "--threads", "1",
            "--run-name", "interrupted"]
    process = start(argv, tmp_path)
    wait_for(process, "iteration      100/", "stdout")  # two checkpoints written
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err
    last = err.strip().splitlines()[-1]
    assert "Traceback" not in err and last.startswith("interrupted at iteration"), err
    assert "the last good checkpoint is runs/interrupted/checkpoint.pt (iteration" in last
    command = last.split("`")[1]
    assert command.startswith("python ") and command.endswith(" --resume")
    assert leftovers(tmp_path) == []
    # the command it names continues the run (here to 200 iterations: --iterations may change on resume)
    resumed = subprocess.run([sys.executable, *command.split()[1:], "--iterations", "200"], cwd=tmp_path,
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0 and "resumed runs/interrupted at iteration" in resumed.stdout, resumed.stderr


def test_ctrl_c_while_the_dataset_is_rolled_out_leaves_nothing_behind(tmp_path):
    cache = tmp_path / "cache"
    argv = [os.path.join(ROOT, "b3c_coda.py"), "--task", "hc-k1", "--dataset", "e", "--dataset-episodes", "200",
            "--threads", "1"]
    process = start(argv, tmp_path, {"CODA_DATA_DIR": str(cache)})
    wait_for(process, "building hc-k1 e", "stderr")
    time.sleep(1)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err
    last = err.strip().splitlines()[-1]
    assert "Traceback" not in err and last.startswith("interrupted while the dataset was loaded or rolled out"), err
    assert last.endswith("starts again") and "--resume" not in last
    assert not glob.glob(str(cache / "*.npz")) and leftovers(tmp_path) == []
    assert not os.path.exists(tmp_path / "runs" / "b3c_coda__hc-k1__e__0")  # a rerun needs no --resume


# torch.save on a full disk: part of the file is written, then "[enforce fail at inline_container.cc:672] .
# unexpected pos ..." (what a user saw); here the third checkpoint write fails so
FULL_DISK = """
import runpy, sys, torch
save, calls = torch.save, []
def save_on_a_full_disk(obj, path, *args, **kwargs):
    calls.append(path)
    if str(path).startswith("runs/full/checkpoint.pt") and sum("checkpoint" in str(p) for p in calls) == 3:
        open(path, "wb").write(b"PK partial")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 4096 vs 4044")
    return save(obj, path, *args, **kwargs)
torch.save = save_on_a_full_disk
sys.argv = sys.argv[1:]
sys.path.insert(0, __import__("os").path.dirname(sys.argv[0]))
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def test_a_full_disk_during_a_checkpoint_keeps_the_previous_one(tiny_hck1, tmp_path):
    argv = [os.path.join(ROOT, "b3c_coda.py"), "--task", "hc-k1", "--dataset", tiny_hck1, "--hidden", "32",
            "--iterations", "200", "--log-every", "50", "--eval-every", "1000", "--threads", "1",
            "--run-name", "full"]
    failed = subprocess.run([sys.executable, "-c", FULL_DISK, *argv], cwd=tmp_path, capture_output=True, text=True,
                            timeout=300)
    assert failed.returncode == 1 and "Traceback" not in failed.stderr, failed.stderr
    (line,) = failed.stderr.strip().splitlines()[-1:]
    assert line.startswith("could not write runs/full/checkpoint.pt ([enforce fail at inline_container.cc:672]")
    assert "the last good checkpoint is runs/full/checkpoint.pt (iteration 100)" in line and "--resume" in line
    assert leftovers(tmp_path) == []
    resumed = subprocess.run([sys.executable, *argv, "--resume"], cwd=tmp_path, capture_output=True, text=True,
                             timeout=300)
    assert resumed.returncode == 0 and "resumed runs/full at iteration 100" in resumed.stdout, resumed.stderr
