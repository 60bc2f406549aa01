"""A copied baseline works like the original, as docs/add_your_own.md promises: a copy of either algorithm file
under a new name, in a folder with the helpers, trains, resumes its own checkpoint, and messages.py evaluates and
ablates its model.pt, with no shared module edited."""

import os
import shutil
import subprocess
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HELPERS = ("record.py", "envs.py", "data.py", "mappo.py", "messages.py")


def run(folder, *argv) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *argv], cwd=folder, capture_output=True, text=True, timeout=300,
                          env=os.environ | {"OMP_NUM_THREADS": "1"})


@pytest.mark.parametrize("original", ["b3c_coda.py", "omiga_coda.py"])
def test_a_copy_trains_resumes_and_is_analysed(original, tiny_hck1, tmp_path):
    folder = tmp_path / "my_project"
    folder.mkdir()
    for name in HELPERS:
        shutil.copy(os.path.join(ROOT, name), folder)
    copy = f"my_{original.split('_')[0]}.py"
    shutil.copy(os.path.join(ROOT, original), folder / copy)
    train = [copy, "--task", "hc-k1", "--dataset", tiny_hck1, "--hidden", "32", "--log-every", "100",
             "--eval-every", "100", "--eval-episodes", "2", "--threads", "1"]

    first = run(folder, *train, "--iterations", "200")
    assert first.returncode == 0, first.stderr
    run_dir = folder / "runs" / f"{copy.removesuffix('.py')}_coda__hc-k1__hc-k1-tiny.npz__0"
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["script"] == copy
    resumed = run(folder, *train, "--iterations", "300", "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert (run_dir / "metrics.csv").read_text().splitlines()[-1].startswith("300,")
    original_resumes = run(folder, os.path.join(ROOT, original), *train[1:], "--iterations", "400", "--resume",
                           "--run-name", run_dir.name)
    assert f"was trained by {copy}: use it with {copy}" in original_resumes.stderr  # a checkpoint is its script's

    ablated = run(folder, "messages.py", str(run_dir / "model.pt"), "--messages", "own", "others-shuffled",
                  "--eval-episodes", "2", "--threads", "1")
    assert ablated.returncode == 0, ablated.stderr
    assert "messages own" in ablated.stdout and "messages others-shuffled" in ablated.stdout

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (folder / copy).rename(elsewhere / copy)  # the script no longer lies beside messages.py
    refused = run(folder, "messages.py", str(run_dir / "model.pt"), "--eval-episodes", "2")
    assert refused.returncode == 1 and refused.stderr.strip().endswith("give its file with --script")
    assert len(refused.stderr.strip().splitlines()) == 1
    wrong = run(folder, "messages.py", str(run_dir / "model.pt"), "--script", os.path.join(ROOT, original))
    assert f"was written by {copy}, not by {original}" in wrong.stderr
    given = run(folder, "messages.py", str(run_dir / "model.pt"), "--script", str(elsewhere / copy),
                "--eval-episodes", "2", "--threads", "1")
    assert given.returncode == 0, given.stderr


@pytest.mark.parametrize("name", ["b3c_coda", "omiga_coda"])
def test_the_contracts_a_copy_keeps(name, tiny_hck1):
    """docs/add_your_own.md, Adding an algorithm: what record.py and messages.py call on an algorithm file."""
    import importlib
    import inspect

    import data
    import messages

    module = importlib.import_module(name)
    assert list(inspect.signature(module.make_learner).parameters) == [
        "args", "n_agents", "obs_dim", "act_dim", "state_dim", "device", "buffer"]
    assert list(inspect.signature(module.Actor).parameters) == [
        "n_agents", "obs_dim", "act_dim", "hidden", "comm", "message_dim", "heads", "self_only"]
    assert list(inspect.signature(module.evaluate).parameters)[:6] == [
        "actor", "task", "episodes", "seed", "device", "obs_convention"]

    args = module.Args(task="hc-k1", dataset=tiny_hck1, hidden=32)
    buffer = data.ReplayBuffer(data.load("hc-k1", tiny_hck1), seed=0)
    (n_agents, obs_dim), (_, act_dim), (state_dim,) = (buffer.shapes[k] for k in ("obs", "action", "state"))
    learner, in_effect = module.make_learner(args, n_agents, obs_dim, act_dim, state_dim, "cpu", buffer)
    assert isinstance(in_effect, dict) and isinstance(learner.actor, module.Actor)
    metrics = learner.update(buffer.sample(8))
    assert tuple(metrics) == tuple(learner.metrics)
    assert all(isinstance(network, torch.nn.Module) for network in learner.networks)
    learner.load_state_dict(learner.state_dict())

    comm = learner.actor.comm
    assert isinstance(comm.message, torch.nn.Linear) and comm.query_key_value.bias is None
    assert isinstance(comm.norm, torch.nn.LayerNorm) and comm.heads == 1 and comm.self_only is False
    e = learner.actor.encoder(torch.cat([buffer.sample(8)["obs"], learner.actor.agent_ids.expand(8, -1, -1)], -1))
    torch.testing.assert_close(messages.attend(comm, *messages.own_messages(comm, e))[0], comm(e))
