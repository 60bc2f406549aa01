"""messages.py: the message ablation replaces what the agents hear and nothing else, Eq. 5 written out is the
communication module, a saved actor of either script evaluates from the command line to what its run evaluated,
and the probe finds what a message carries (and nothing in noise)."""

import json
import os

import numpy as np
import pytest
import torch
from conftest import run_warm

import b3c_coda
import envs
import messages
import record

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def received(actor, obs, ablation, seed=0):
    """What the policy layer gets from the communication module under a message ablation."""
    got = []
    handle = actor.policy_layer.register_forward_pre_hook(
        lambda module, inputs: got.append(inputs[0][..., -8:])
    )  # [e, m]
    hook = messages.replace_received_messages(actor, ablation, torch.Generator().manual_seed(seed))
    actor.act(obs)
    handle.remove()
    if hook is not None:
        hook.remove()
    return got[0]


@pytest.fixture
def actor_and_obs():
    torch.manual_seed(0)
    return b3c_coda.Actor(n_agents=3, obs_dim=4, act_dim=2, hidden=16, comm=True), torch.randn(5, 3, 4)


def test_attention_written_out_is_the_communication_module(actor_and_obs):
    actor, obs = actor_and_obs
    e = actor.encoder(torch.cat([obs, actor.agent_ids.expand(5, -1, -1)], -1))
    c = actor.comm.message(e)
    heard = c[:, None].expand(-1, 3, -1, -1)  # every agent hears every agent's own message
    torch.testing.assert_close(messages.attend(actor.comm, c, heard)[0], actor.comm(e))
    heads = b3c_coda.Communication(16, 8, heads=2)
    c = heads.message(e)
    torch.testing.assert_close(messages.attend(heads, c, c[:, None].expand(-1, 3, -1, -1))[0], heads(e))


def test_others_shuffled_keeps_the_own_message_and_borrows_the_others_from_another_environment(actor_and_obs):
    """With two environments the only derangement swaps them: agent i in environment 0 hears its own message and
    the others' of environment 1, which is what it would receive with the others' observations of environment 1."""
    actor, obs = actor_and_obs
    obs = obs[:2]
    got = received(actor, obs, "others-shuffled")
    for i in range(3):
        mixed = obs[[1, 0]].clone()
        mixed[0, i] = obs[0, i]  # agent i keeps its observation; the others' come from environment 1
        torch.testing.assert_close(got[0, i], received(actor, mixed, "own")[0, i])
    assert not torch.allclose(got, received(actor, obs, "output-shuffled"))  # the old ablation also moved c^i


def test_a_derangement_moves_every_environment():
    generator = torch.Generator().manual_seed(0)
    for _ in range(50):
        order = messages.derangement(5, generator, "cpu")
        assert sorted(order.tolist()) == list(range(5)) and (order != torch.arange(5)).all()


def test_others_mean_and_self_only(actor_and_obs):
    actor, obs = actor_and_obs
    e = actor.encoder(torch.cat([obs, actor.agent_ids.expand(5, -1, -1)], -1))
    c = actor.comm.message(e)
    heard = c.mean(0, keepdim=True).expand_as(c)[:, None].repeat(1, 3, 1, 1)
    for i in range(3):
        heard[:, i, i] = c[:, i]
    torch.testing.assert_close(received(actor, obs, "others-mean"), messages.attend(actor.comm, c, heard)[0])
    obs = obs.clone().requires_grad_(True)
    hook = messages.replace_received_messages(actor, "self-only", torch.Generator())
    actor.act(obs)[:, 1].sum().backward()  # agent 1's action, with no one to listen to
    hook.remove()
    assert obs.grad[:, [0, 2]].abs().sum() == 0 and obs.grad[:, 1].abs().sum() > 0
    W_v = actor.comm.query_key_value.weight.split(8)[2]
    torch.testing.assert_close(received(actor, obs.detach(), "self-only"), actor.comm.norm(c + c @ W_v.T))


def test_whole_output_ablations_and_their_refusals(actor_and_obs):
    actor, obs = actor_and_obs
    own = received(actor, obs, "own")
    shuffled = received(actor, obs, "output-shuffled")
    assert sorted(map(tuple, shuffled.reshape(5, -1).tolist())) == sorted(map(tuple, own.reshape(5, -1).tolist()))
    torch.testing.assert_close(received(actor, obs, "output-mean"), own.mean(0, keepdim=True).expand_as(own))
    torch.testing.assert_close(received(actor, obs, "own"), own)  # the hooks are gone
    with pytest.raises(ValueError, match="does not communicate"):
        messages.replace_received_messages(b3c_coda.Actor(3, 4, 2, 16, comm=False), "others-mean", torch.Generator())
    with pytest.raises(ValueError, match="needs at least 2 evaluation episodes"):
        received(actor, obs[:1], "others-shuffled")


def test_attention_weights_are_the_ones_the_module_uses():
    """Each receiver's weights are a distribution over the senders, and weighting the value vectors by them gives
    back the communication module's output."""
    torch.manual_seed(0)
    for heads in (1, 2):
        comm = b3c_coda.Communication(encoding_dim=5, message_dim=4, heads=heads)
        e = torch.randn(3, 6, 5)
        weights = messages.attend(comm, *messages.own_messages(comm, e))[1]
        assert weights.shape == (3, 6, 6)
        torch.testing.assert_close(weights.sum(-1), torch.ones(3, 6))
        if heads == 1:
            c = comm.message(e)
            v = c @ comm.query_key_value.weight.split(4)[2].T
            expected = torch.nn.functional.layer_norm(c + weights @ v, (4,), comm.norm.weight, comm.norm.bias)
            torch.testing.assert_close(comm(e), expected)


def synthetic_recording(message_of_hidden: bool, episodes=40, steps=50, seed=0):
    """Two agents; agent i observes 3 state entries and not the other 2, which its message encodes (linearly, with
    a little noise) or not at all (noise)."""
    rng = np.random.default_rng(seed)
    rows = episodes * steps
    state = rng.normal(size=(rows, 5))
    obs = np.stack([state[:, :3], state[:, :3]], 1)
    hidden = state[:, 3:]
    message = hidden @ rng.normal(size=(2, 4)) + 0.05 * rng.normal(size=(rows, 4)) if message_of_hidden else \
        rng.normal(size=(rows, 4))
    encoding = np.tanh(state[:, :3] @ rng.normal(size=(3, 16)))  # rich features of the observation alone
    return {"obs": obs, "state": state, "message": np.stack([message, message], 1),
            "encoding": np.stack([encoding, encoding], 1), "episode": np.repeat(np.arange(episodes), steps)}


def test_the_probe_finds_what_a_message_carries_and_nothing_in_noise():
    hidden = [np.array([3, 4]), np.array([3, 4])]
    carried = messages.probe(synthetic_recording(True), hidden, reps=200)
    noise = messages.probe(synthetic_recording(False), hidden, reps=200)
    for agent in carried:
        assert abs(agent["r2_obs"]) < 0.05 and agent["r2_obs_and_message"] > 0.98 and agent["lo"] > 0.9
        assert abs(agent["r2_obs_and_own_encoding"]) < 0.05  # the control: o^i's own features know nothing of it
        assert agent["beyond_lo"] > 0.9  # the message carries it beyond them
    for agent in noise:
        assert abs(agent["r2_obs_and_message"]) < 0.05 and agent["lo"] < 0 < agent["hi"]
        assert agent["beyond_lo"] < 0.02


def test_the_probe_does_not_overfit_features_too_many_for_the_rows():
    """Few short episodes and many noise features (as 256 encodings on predator-prey): a fixed small penalty fits
    the noise and scores far below zero on the held-out episodes; the cross-validated one shrinks it to about 0."""
    recording = synthetic_recording(False, episodes=12, steps=12)
    rng = np.random.default_rng(1)
    recording["encoding"] = np.repeat(rng.normal(size=(12 * 12, 1, 120)), 2, 1)
    for agent in messages.probe(recording, [np.array([3, 4]), np.array([3, 4])], reps=50):
        assert agent["r2_obs_and_own_encoding"] > -0.1 and agent["r2_all"] > -0.1
        assert -0.05 < agent["beyond_lo"] <= agent["beyond_hi"] < 0.05
        assert max(agent["penalties"][2:]) >= 1  # the noise features got a large penalty


def test_a_feature_far_outside_its_training_range_does_not_wreck_the_fit():
    """A unit that fires once in training and strongly in a held-out episode (as a rarely active ReLU of an
    encoding) is clipped to its training range instead of extrapolated."""
    recording = synthetic_recording(True)
    rare = np.zeros((len(recording["episode"]), 2, 1))
    rare[3], rare[-5] = 1.0, 500.0  # a training row and a row of the last, held-out episode
    recording["encoding"] = np.concatenate([recording["encoding"], rare], 2)
    for agent in messages.probe(recording, [np.array([3, 4]), np.array([3, 4])], reps=50):
        assert abs(agent["r2_obs_and_own_encoding"]) < 0.05 and agent["r2_all"] > 0.95  # -2.6 and 0.985 unclipped


def test_the_probe_knows_what_each_view_leaves_out_and_says_so_where_nothing_is(tmp_path):
    hidden = messages.unobserved("hc-k0")
    env = envs.make("hc-k0", 1)
    for view, left_out in zip(env.obs_index, hidden):
        assert not set(view) & set(left_out) and set(view) | set(left_out) == set(range(env.state_dim))
    assert messages.unobserved("hc") is None
    # predator-prey: what an agent does not observe is the other predators' observations, the rest of the state
    env = envs.make("pp-0.5", 4, seed=0)
    obs, state = env.reset()
    for i, left_out in enumerate(messages.unobserved("pp-0.5")):
        assert len(left_out) == 32
        np.testing.assert_array_equal(np.delete(state, left_out, axis=1), obs[:, i])
    torch.manual_seed(0)
    actor = b3c_coda.Actor(6, 17, 1, 16, comm=True)
    model = {"n_agents": 6, "obs_dim": 17, "act_dim": 1, "obs_convention": "raw", "dataset_return_mean": 1.0}
    record.save_model(str(tmp_path / "model.pt"), "b3c_coda.py", actor, b3c_coda.Args(task="hc", hidden=16), model, 1)
    (code, out, err), = run_warm("messages.py", [[[str(tmp_path / "model.pt"), "--eval-episodes", "8", "--probe",
                                                   str(tmp_path / "probe.json"), "--threads", "1"], None]], tmp_path)
    assert code == 0 and "nothing is unobserved" in out, err
    assert json.load(open(tmp_path / "probe.json"))["unobserved"] is None


def test_a_probe_of_a_partially_observable_actor_runs_from_the_command_line(tmp_path):
    torch.manual_seed(0)
    actor = b3c_coda.Actor(6, 2, 1, 16, comm=True)
    model = {"n_agents": 6, "obs_dim": 2, "act_dim": 1, "obs_convention": "raw", "dataset_return_mean": 1.0}
    record.save_model(str(tmp_path / "model.pt"), "b3c_coda.py", actor, b3c_coda.Args(task="hc-k0", hidden=16), model,
                      1)
    (code, out, err), = run_warm("messages.py", [[[str(tmp_path / "model.pt"), "--eval-episodes", "8", "--probe",
                                                   str(tmp_path / "probe.json"), "--threads", "1"], None]], tmp_path)
    assert code == 0, err
    agents = json.load(open(tmp_path / "probe.json"))["agents"]
    assert len(agents) == 6 and all(a["unobserved"] == 15 and a["lo"] <= a["difference"] <= a["hi"] for a in agents)
