"""sweep.py --launcher slurm on a real one-node Slurm (tests/slurm_cluster.sh: Debian's slurm-wlm and munge,
without accounting), started outside the repository root: a cancelled run reported and resumed to the metrics of
the uninterrupted run, a preempted run requeued and resumed inside its job, a second sweep that waits for the
first's jobs instead of submitting them again and ends on SIGTERM with one line, and a lost job reported."""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

import suites


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLUSTER = os.path.join(ROOT, "tests", "slurm_cluster.sh")
ITERATIONS, EVAL_EVERY = 1500, 500  # a checkpoint at every evaluation: the stop signal lands before the second


@pytest.fixture
def slurm(tmp_path):
    """SLURM_CONF of a one-node Slurm on this machine, stopped after the test."""
    missing = [tool for tool in ("slurmctld", "slurmd", "munged") if shutil.which(tool) is None]
    if missing or os.geteuid() != 0:
        pytest.skip("needs root and Debian's slurm-wlm and munge (.ci/run installs them): "
                    f"missing {', '.join(missing) or 'root'}")
    folder = tmp_path / "cluster"
    started = subprocess.run(["bash", CLUSTER, "start", str(folder)], capture_output=True, text=True, timeout=120)
    try:
        assert started.returncode == 0, started.stdout + started.stderr
        yield str(folder / "slurm.conf")
    finally:
        subprocess.run(["bash", CLUSTER, "stop", str(folder)], timeout=60)


def sweep_command(workdir, dataset, seeds=("0",), variants=("comm", "no-comm")):
    return [sys.executable, os.path.join(ROOT, "study", "sweep.py"), "--tasks", "pp-0.5", "--datasets", dataset,
            "--variants", *variants, "--seeds", *seeds, "--iterations", str(ITERATIONS), "--eval-every",
            str(EVAL_EVERY), "--eval-episodes", "2", "--launcher", "slurm", "--slurm-time", "10",
            "--slurm-poll", "1", "--slurm-grace", "10",  # a local file system: results appear at once
            "--workdir", str(workdir), "--results-dir", str(workdir / "results")]


def wait_for(condition, what: str, seconds: float = 240):
    deadline = time.time() + seconds
    while not condition():
        assert time.time() < deadline, f"waited {seconds} s for {what}"
        time.sleep(1)


def checkpointed(workdir, name) -> bool:
    """Whether the run has its checkpoint at EVAL_EVERY (its metrics.csv is written just before)."""
    path = workdir / "runs" / name / "metrics.csv"
    return path.exists() and any(line.startswith(f"{EVAL_EVERY},") for line in open(path))


def job_of(workdir, name) -> str:
    path = workdir / "logs" / "submitit" / "jobs.json"
    return json.load(open(path)).get(name, "") if path.exists() else ""


def running(conf, job_id) -> bool:
    states = subprocess.run(["squeue", "-h", "-r", "-j", job_id, "-o", "%T"], capture_output=True, text=True,
                            env=os.environ | {"SLURM_CONF": conf}).stdout
    return "RUNNING" in states


def without_times(path):
    with open(path, newline="") as f:
        return [{k: v for k, v in row.items() if k not in ("seconds", "iterations_per_second")}
                for row in csv.DictReader(f)]


def test_a_sweep_on_a_one_node_slurm(slurm, tiny_pp, tmp_path):
    env = os.environ | {"SLURM_CONF": slurm}
    outside = tmp_path / "elsewhere"  # the sweep starts outside the repository root
    outside.mkdir()
    workdir = tmp_path / "work"
    coda, plain = "b3c_coda__pp-0.5__pp-tiny.npz__0", "b3c__pp-0.5__pp-tiny.npz__0"
    first = subprocess.Popen(sweep_command(workdir, tiny_pp), cwd=outside, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True)
    wait_for(lambda: job_of(workdir, coda) and job_of(workdir, plain), "the submission")
    # a second sweep while the jobs run submits nothing, and SIGTERM ends it with one line naming them
    second = subprocess.Popen(sweep_command(workdir, tiny_pp), cwd=outside, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    wait_for(lambda: checkpointed(workdir, plain) and checkpointed(workdir, coda), "both runs' first checkpoint")
    second.send_signal(signal.SIGTERM)
    out, err = second.communicate(timeout=60)
    assert "2 runs are already queued or running" in out and "submitted" not in out, out + err
    assert second.returncode == 1 and "sweep stopped; 2 jobs still queued or running go on" in err, err
    assert "Traceback" not in err and f"scancel {job_of(workdir, coda).split('_')[0]}" in err
    # cancel one run; preempt the other (Slurm's warning signal), which submitit requeues and the run resumes
    subprocess.run(["scancel", job_of(workdir, plain)], env=env, check=True)
    subprocess.run(["scancel", "--signal=USR2", job_of(workdir, coda)], env=env, check=True)
    out, _ = first.communicate(timeout=600)
    assert first.returncode == 1, out
    assert f"{plain}: FAILED" in out and "training process killed by SIGTERM" in out, out
    assert f"{coda}: score" in out and "1 finished, 1 failed" in out, out
    log = open(workdir / "logs" / f"{coda}.log").read()
    assert "stopped by SIGUSR2 at iteration" in log and "resumed" in log, log
    assert os.path.exists(workdir / "results" / coda / "messages.json")

    # the uninterrupted run, beside the rerun that resumes the cancelled one
    reference = tmp_path / "reference"
    reference.mkdir()
    spec = suites.Spec("b3c", False, "pp-0.5", tiny_pp, 0)
    straight = subprocess.Popen(spec.command(ITERATIONS, EVAL_EVERY, eval_episodes=2), cwd=reference,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rerun = subprocess.run(sweep_command(workdir, tiny_pp), cwd=outside, env=env, capture_output=True, text=True,
                           timeout=600)
    assert straight.wait(timeout=600) == 0
    assert rerun.returncode == 0 and "1/2 runs done; 1 to run" in rerun.stdout, rerun.stdout + rerun.stderr
    assert "resumed" in open(workdir / "logs" / f"{plain}.log").read()
    assert without_times(workdir / "results" / plain / "metrics.csv") == without_times(
        reference / "runs" / plain / "metrics.csv")

    # a lost job (its submitit process killed, as an out-of-memory kill would): reported, and the sweep ends
    lost = "b3c__pp-0.5__pp-tiny.npz__1"
    third = subprocess.Popen(sweep_command(workdir, tiny_pp, seeds=("1",), variants=("no-comm",)), cwd=outside,
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wait_for(lambda: job_of(workdir, lost) and running(slurm, job_of(workdir, lost)), "the job to start")
    # the job's Python process alone, not srun, whose command line holds the same words: a killed srun ends the step
    # with a SIGTERM, which run_one survives and reports as the training's own failure
    submitit_process = "^[^ ]*python[^ ]* -u -m submitit[.]core[.]_submit"
    wait_for(lambda: subprocess.run(["pkill", "-9", "-f", submitit_process]).returncode == 0,
             "submitit's process", seconds=60)
    out, _ = third.communicate(timeout=300)
    assert third.returncode == 1, out
    assert f"{lost}: FAILED" in out and f"job {job_of(workdir, lost)} ended without a result (FAILED)" in out, out
    assert "0 finished, 1 failed" in out
