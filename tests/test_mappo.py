"""The behaviour-policy trainer: a short run, --resume, and the shipped policies."""

import csv
import glob
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import envs
import mappo
from conftest import run_warm

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


TRAIN = [
    "--task",
    "pp-0.5",
    "--num-envs",
    "2",
    "--num-steps",
    "32",
    "--eval-every",
    "64",
    "--eval-episodes",
    "1",
    "--update-epochs",
    "2",
    "--run-name",
    "t",
]


def train(cwd, *args) -> subprocess.CompletedProcess:
    ((code, out, err),) = run_warm("mappo.py", [[TRAIN + list(args), None]], cwd)
    return subprocess.CompletedProcess(["mappo.py", *TRAIN, *args], code, out, err)


def test_short_run_then_resume(tmp_path):
    first = train(tmp_path, "--total-steps", "128")
    assert first.returncode == 0, first.stderr
    run_dir = tmp_path / "runs" / "t"
    assert sorted(os.listdir(run_dir / "policies")) == ["step_000000064.pt", "step_000000128.pt"]
    with open(run_dir / "progress.csv", "a") as f:  # a row written after the checkpoint, before a kill
        f.write("192,0,,,,0,0,0,0,0\n")
    resumed = train(tmp_path, "--total-steps", "256", "--resume")
    assert resumed.returncode == 0 and "resumed" in resumed.stdout, resumed.stderr
    with open(run_dir / "progress.csv") as f:
        steps = [int(row["step"]) for row in csv.DictReader(f)]
    assert steps == [64, 128, 192, 256]  # continued where it stopped, no step repeated
    actor, snapshot = mappo.load_policy(str(run_dir / "policies" / "step_000000256.pt"))
    assert snapshot["task"] == "pp-0.5" and snapshot["step"] == 256


def test_evaluate_flag_reports_the_deterministic_return(tmp_path):
    path = str(tmp_path / "runs" / "t" / "policies" / "step_000000064.pt")
    jobs = [[TRAIN + ["--total-steps", "64"], None], [["--evaluate", path, "--eval-episodes", "2"], None]]
    (trained, _, train_err), (code, out, err) = run_warm("mappo.py", jobs, tmp_path)
    assert trained == 0 and code == 0, train_err + err
    actor, _ = mappo.load_policy(path)
    mean, std = mappo.evaluate(actor, "pp-0.5", 2, seed=123)  # the numbers docs/behaviour_policies.md reports
    assert f"deterministic return {mean:.1f} +- {std:.1f} over 2 episodes" in out


def test_resume_without_checkpoint_fails_clearly(tmp_path):
    result = train(tmp_path, "--total-steps", "64", "--resume")
    assert result.returncode != 0 and "no checkpoint" in result.stderr


SHIPPED = sorted(
    glob.glob(os.path.join(ROOT, "policies", "*", "*.pt"))
    + glob.glob(os.path.join(ROOT, "policies", "*", "mr", "*.pt"))
)


@pytest.mark.skipif(not SHIPPED, reason="no shipped policies")
@pytest.mark.parametrize("path", SHIPPED, ids=[os.path.relpath(p, ROOT) for p in SHIPPED])
def test_shipped_policy_acts(path):
    actor, snapshot = mappo.load_policy(path)
    env = envs.make(snapshot["task"], 3, seed=0)
    obs, _ = env.reset()
    with torch.no_grad():
        mean, std = actor(torch.from_numpy(obs))
    assert mean.shape == (3, env.n_agents, env.act_dim) and torch.isfinite(mean).all() and (std > 0).all()
    env.step(np.clip(mean.numpy(), -1, 1))


def test_the_trainer_does_not_import_the_dataset_module():
    """data.py reads behaviour policies through mappo.load_policy; mappo.py needs nothing of data.py."""
    result = subprocess.run(
        [sys.executable, "-c", "import sys, mappo; print('data' in sys.modules)"],
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
        capture_output=True,
        text=True,
    )
    assert result.stdout.strip() == "False", result.stderr


def test_the_converted_swimmer_policies_act_on_the_mirrored_joints_as_before():
    """A shipped swimmer policy with its sign buffers reset to ones is the policy as trained, in the earlier axes: the
    converted one, fed the new swimmer's observations (those of rot1..rot9 negated), gives that policy's action
    mean with rot1..rot9's torques negated, exactly."""
    import envs

    actor, _ = mappo.load_policy(os.path.join(ROOT, "policies", "sw-k0", "e.pt"))
    as_trained, _ = mappo.load_policy(os.path.join(ROOT, "policies", "sw-k0", "e.pt"))
    as_trained.obs_sign.fill_(1)
    as_trained.action_sign.fill_(1)
    env = envs.make("sw-k0", 1)
    rot = envs.ROBOTS["sw"].joints
    flipped = [i for k in range(1, 10) for i in (rot[f"rot{k}"].qpos, rot[f"rot{k}"].qvel)]
    sign = np.where(np.isin(env.obs_index, flipped), -1.0, 1.0)
    assert (sign == actor.obs_sign.numpy()).all()
    old_obs = torch.randn(7, 5, 4)
    mean, std = actor(old_obs * actor.obs_sign)  # the same joint state, seen in the new axes
    old_mean, old_std = as_trained(old_obs)
    assert torch.equal(mean, old_mean * actor.action_sign) and torch.equal(std, old_std)
    torque_sign = np.where(np.isin(env.action_index, list(range(1, 10))), -1.0, 1.0)
    assert (torque_sign == actor.action_sign.numpy()).all() and (actor.action_sign == -1).sum() == 9


class CreatesAFile:
    """A pickle that, when loaded with weights_only=False, creates a file: what a crafted policy file can do."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return open, (self.path, "w")


def test_a_policy_file_is_data_not_code(tmp_path):
    crafted, victim = tmp_path / "e.pt", tmp_path / "created_on_load"
    torch.save({"task": "hc", "actor": CreatesAFile(str(victim))}, crafted)
    with pytest.raises(ValueError, match=f"policy {crafted} is not a readable policy snapshot"):
        mappo.load_policy(str(crafted))
    assert not victim.exists()
