"""Shared fixtures: small untrained behaviour policies and tiny datasets rolled out of them."""

import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import data  # noqa: E402
import envs  # noqa: E402
import mappo  # noqa: E402


def write_policy(path, task, seed=0, hidden=16):
    """An untrained mappo.py policy snapshot, as the trainer writes it."""
    torch.manual_seed(seed)
    env = envs.make(task, 1)
    actor = mappo.Actor(env.n_agents, env.obs_dim, env.act_dim, hidden)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    torch.save(mappo.policy_snapshot(actor, mappo.Args(task=task, hidden=hidden), 0, 0.0, 0.0), path)
    return path


@pytest.fixture(scope="session")
def policy_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("policies")
    for quality, seed in (("e", 0), ("m", 1), ("m1", 2), ("m2", 3)):
        for task in ("hc-k1", "hop", "pp-0.5"):
            write_policy(str(root / task / f"{quality}.pt"), task, seed)
    for k in range(3):
        write_policy(str(root / "hop" / "mr" / f"step_{k}.pt"), "hop", 10 + k)
    return str(root)


@pytest.fixture
def cached(policy_dir, tmp_path, monkeypatch):
    """data.load() reads the small policies and caches under a fresh folder."""
    monkeypatch.setattr(data, "POLICY_DIR", policy_dir)
    monkeypatch.setenv("CODA_DATA_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture(scope="session")
def tiny_hck1(policy_dir, tmp_path_factory):
    """A 4-episode hc-k1 dataset (4000 transitions) saved as .npz."""
    dataset = data.rollout("hc-k1", [os.path.join(policy_dir, "hc-k1", "e.pt")], episodes=4, seed=0, progress=False)
    path = str(tmp_path_factory.mktemp("datasets") / "hc-k1-tiny.npz")
    data.save(dataset, path)
    return path


def assert_reload_gives_identical_actions(module, learner, buffer, path):
    """Train a few steps, save the actor as the script does, reload it, compare deterministic actions."""
    for _ in range(3):
        learner.update(buffer.sample(16))
    module.save_model(path, learner.actor, learner.args, 6, 4, 1, None, 1.0, iteration=3)
    actor, saved = module.load_model(path, torch.device("cpu"))
    obs = torch.randn(7, 6, 4)
    assert saved["iteration"] == 3 and torch.equal(actor.act(obs), learner.actor.act(obs))
