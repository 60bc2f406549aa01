"""What b3c_coda.py and omiga_coda.py promise alike: the pieces both files carry are the same code, a
diverging run stops with one message, and published OMIGA files train. (test_records.py: a run stopped
anywhere and resumed gives the same record as one that was never stopped.)"""

import inspect
import os
import subprocess
import sys

import pytest
import torch

from conftest import write_omiga

import b3c_coda
import omiga_coda

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("name", ["Communication", "soft_update", "replace_received_messages", "evaluate"])
def test_pieces_in_both_files_are_the_same_code(name):
    assert inspect.getsource(getattr(b3c_coda, name)) == inspect.getsource(getattr(omiga_coda, name))


def test_the_main_loop_and_everything_below_it_is_the_same_code():
    """From train() to the end of the file (the run record, its checks and the command line), one copy."""
    tails = []
    for module in (b3c_coda, omiga_coda):
        source = inspect.getsource(module)
        tails.append(source[source.index("def train(args: Args):"):])
    assert tails[0] == tails[1]


def run(script, *args, cwd):
    return subprocess.run([sys.executable, os.path.join(ROOT, script), *args, "--threads", "1"], cwd=cwd,
                          capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize("script", ["b3c_coda.py", "omiga_coda.py"])
def test_divergence_stops_the_run_with_one_message_and_saves_nothing(tiny_hck1, tmp_path, script):
    result = run(script, "--task", "hc-k1", "--dataset", tiny_hck1, "--learning-rate", "1e6", "--iterations", "100",
                 "--log-every", "10", "--eval-every", "10", "--eval-episodes", "1", "--hidden", "32", "--run-name", "d",
                 cwd=tmp_path)
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert "training diverged at iteration 10:" in result.stderr and "not finite" in result.stderr
    assert not (tmp_path / "runs" / "d" / "model.pt").exists() and not (tmp_path / "runs" / "d" / "checkpoint.pt").exists()


def test_divergence_message_names_the_last_good_checkpoint():
    import b3c_coda

    network = torch.nn.Linear(2, 2)
    b3c_coda.stop_if_diverged({"critic_loss": 1.0}, [network], 30, "runs/r/checkpoint.pt", 20)  # all finite: goes on
    with pytest.raises(SystemExit, match=r"iteration 30: critic_loss not finite; the last good checkpoint is "
                                         r"runs/r/checkpoint.pt \(iteration 20\)"):
        b3c_coda.stop_if_diverged({"critic_loss": float("nan"), "bc_loss": 0.1}, [network], 30, "runs/r/checkpoint.pt", 20)
    with torch.no_grad():
        network.weight[0, 0] = float("inf")  # the last step of a window can break the weights before any loss shows it
    with pytest.raises(SystemExit, match="the weights not finite"):
        b3c_coda.stop_if_diverged({"critic_loss": 1.0}, [network], 30, "runs/r/checkpoint.pt", 20)


@pytest.mark.parametrize("script", ["b3c_coda.py", "omiga_coda.py"])
def test_trains_on_a_published_omiga_file(tmp_path, script):
    """A file as OMIGA publishes it (s and o both per-agent z-scored, (T, 6, 23)) trains from the command line,
    and evaluation feeds the policies the same convention."""
    path = str(tmp_path / "HalfCheetah-v2-6x1-expert.hdf5")
    write_omiga(path, T=300)
    result = run(script, "--task", "hc", "--dataset", path, "--iterations", "20", "--log-every", "10",
                 "--eval-every", "20", "--eval-episodes", "1", "--hidden", "32", "--run-name", "p", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "eval return" in result.stdout
    assert torch.load(tmp_path / "runs" / "p" / "model.pt", weights_only=False)["obs_transform"] == "omiga"


def test_message_replacement_for_evaluation():
    """What the messages carry: shuffled gives every agent another environment's received messages, mean their
    average over the environments; the agents' own encodings are untouched."""
    import b3c_coda

    torch.manual_seed(0)
    actor = b3c_coda.Actor(n_agents=3, obs_dim=4, act_dim=2, hidden=16, comm=True)
    obs = torch.randn(8, 3, 4)
    own = actor.comm(actor.encoder(torch.cat([obs, actor.agent_ids.expand(8, -1, -1)], -1)))  # (E, N, d_k)
    received = []
    actor.trunk.register_forward_pre_hook(lambda module, inputs: received.append(inputs[0][..., -8:]))  # [e, m]
    for messages in ("shuffled", "mean"):
        hook = b3c_coda.replace_received_messages(actor, messages, torch.Generator().manual_seed(0))
        actor.act(obs)
        hook.remove()
    shuffled, mean = received
    assert not torch.equal(shuffled, own)
    assert sorted(map(tuple, shuffled.reshape(8, -1).tolist())) == sorted(map(tuple, own.reshape(8, -1).tolist()))
    torch.testing.assert_close(mean, own.mean(0, keepdim=True).expand_as(own))
    actor.act(obs)
    torch.testing.assert_close(received[-1], own)  # the hooks are gone
    with pytest.raises(ValueError, match="does not communicate"):
        b3c_coda.replace_received_messages(b3c_coda.Actor(3, 4, 2, 16, comm=False), "mean", torch.Generator())
