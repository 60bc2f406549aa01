"""What b3c_coda.py and omiga_coda.py promise alike: the pieces both files carry are the same code, a
diverging run stops with one message, and published OMIGA files train. (test_records.py: a run stopped
anywhere and resumed gives the same record as one that was never stopped.)"""

import inspect
import json
import os

import numpy as np
import pytest
import torch

from conftest import run_warm, write_omiga

import b3c_coda
import data
import omiga_coda

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("name", ["Communication", "soft_update", "attend", "derangement", "replace_received_messages",
                                  "attention_weights", "evaluate"])
def test_pieces_in_both_files_are_the_same_code(name):
    assert inspect.getsource(getattr(b3c_coda, name)) == inspect.getsource(getattr(omiga_coda, name))


def test_the_main_loop_and_everything_below_it_is_the_same_code():
    """From train() to the end of the file (the run record, its checks and the command line), one copy."""
    tails = []
    for module in (b3c_coda, omiga_coda):
        source = inspect.getsource(module)
        tails.append(source[source.index("def train(args: Args):"):])
    assert tails[0] == tails[1]


@pytest.mark.parametrize("module", [b3c_coda, omiga_coda], ids=["b3c", "omiga"])
@pytest.mark.parametrize("comm", [True, False], ids=["comm", "no-comm"])
def test_500_iterations_on_expert_data_learn_to_run(expert_hck1, module, comm):
    """From an untrained actor, whose cheetah barely moves (a return near 0), 500 iterations on 4 expert episodes
    bring the deterministic return far above it, with and without communication: the algorithm learns."""
    torch.manual_seed(0)
    args = module.Args(task="hc-k1", dataset=expert_hck1, comm=comm, hidden=64)
    buffer = data.ReplayBuffer(data.load("hc-k1", expert_hck1), seed=0)
    learner, _ = module.make_learner(args, 6, 4, 1, 17, torch.device("cpu"), buffer)
    untrained, _ = module.evaluate(learner.actor, "hc-k1", 2, 0, torch.device("cpu"))
    for _ in range(500):
        learner.update(buffer.sample(128))
    trained, _ = module.evaluate(learner.actor, "hc-k1", 2, 0, torch.device("cpu"))
    assert trained > untrained + 0.25 * buffer.return_mean, (untrained, trained, buffer.return_mean)  # 0.25 x 3400


def diverging_run(dataset):
    return ["--task", "hc-k1", "--dataset", dataset, "--learning-rate", "1e6", "--iterations", "100",
            "--log-every", "10", "--eval-every", "10", "--eval-episodes", "1", "--hidden", "32", "--run-name", "d",
            "--threads", "1"]


def short_run(dataset, *extra):
    return ["--task", "hc", "--dataset", dataset, "--iterations", "20", "--log-every", "10", "--eval-every", "20",
            "--eval-episodes", "1", "--hidden", "32", "--threads", "1", *extra]


@pytest.mark.parametrize("script", ["b3c_coda.py", "omiga_coda.py"])
def test_divergence_stops_clearly_and_published_files_train(tiny_hck1, tmp_path, script):
    """A diverging run stops with one message and saves nothing. A file as OMIGA publishes it (s and o both
    per-agent z-scored, (T, 6, 23)) trains from the command line, and evaluation feeds the policies the same
    convention; omiga_coda.py also trains on an OG-MARL Vault (`--dataset <name>.vlt/<uid>`) as flashbax writes one."""
    from test_data import omiga_vault

    path = str(tmp_path / "HalfCheetah-v2-6x1-expert.hdf5")
    fields, _ = write_omiga(path, T=300)
    jobs = [[diverging_run(tiny_hck1), None], [short_run(path, "--run-name", "p"), None]]
    if script == "omiga_coda.py":
        vault = str(tmp_path / "hc_expert.vlt" / "20240101")
        omiga_vault(vault, fields)
        jobs.append([short_run(vault), None])
    diverged, published, *from_vault = run_warm(script, jobs, tmp_path)

    code, _, err = diverged
    assert code != 0 and "Traceback" not in err
    assert "training diverged at iteration 10:" in err and "not finite" in err
    assert not (tmp_path / "runs" / "d" / "model.pt").exists() and not (tmp_path / "runs" / "d" / "checkpoint.pt").exists()

    code, out, err = published
    assert code == 0 and "eval return" in out, err
    assert torch.load(tmp_path / "runs" / "p" / "model.pt", weights_only=True)["obs_convention"] == "omiga"
    # the mixer sees what the official code's sees: agent 0's vector (B3C) or all six side by side (OMIGA), 23 each
    learner = torch.load(tmp_path / "runs" / "p" / "checkpoint.pt", weights_only=True)["learner"]
    mixer_in = learner["critic"]["hyper_b1.weight"].shape[1] if script == "b3c_coda.py" else \
        learner["mixer"]["body.0.weight"].shape[1]
    assert mixer_in == (23 if script == "b3c_coda.py" else 6 * 23)
    in_effect = json.load(open(tmp_path / "runs" / "p" / "run.json"))["in_effect"]
    assert in_effect["mixer_input"].startswith("agent 0's" if script == "b3c_coda.py" else "every agent's")

    for code, out, err in from_vault:
        assert code == 0 and "eval return" in out, err
        assert (tmp_path / "runs" / "omiga_coda__hc__20240101__0" / "model.pt").exists()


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


def received(actor, obs, messages, seed=0):
    """What the policy layer gets from the communication module under a message ablation."""
    got = []
    handle = actor.policy_layer.register_forward_pre_hook(lambda module, inputs: got.append(inputs[0][..., -8:]))  # [e, m]
    hook = b3c_coda.replace_received_messages(actor, messages, torch.Generator().manual_seed(seed))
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
    torch.testing.assert_close(b3c_coda.attend(actor.comm, c, heard), actor.comm(e))
    heads = b3c_coda.Communication(16, 8, heads=2)
    c = heads.message(e)
    torch.testing.assert_close(b3c_coda.attend(heads, c, c[:, None].expand(-1, 3, -1, -1)), heads(e))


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
        order = b3c_coda.derangement(5, generator, "cpu")
        assert sorted(order.tolist()) == list(range(5)) and (order != torch.arange(5)).all()


def test_others_mean_and_self_only(actor_and_obs):
    actor, obs = actor_and_obs
    e = actor.encoder(torch.cat([obs, actor.agent_ids.expand(5, -1, -1)], -1))
    c = actor.comm.message(e)
    heard = c.mean(0, keepdim=True).expand_as(c)[:, None].repeat(1, 3, 1, 1)
    for i in range(3):
        heard[:, i, i] = c[:, i]
    torch.testing.assert_close(received(actor, obs, "others-mean"), b3c_coda.attend(actor.comm, c, heard))
    obs = obs.clone().requires_grad_(True)
    hook = b3c_coda.replace_received_messages(actor, "self-only", torch.Generator())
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
        b3c_coda.replace_received_messages(b3c_coda.Actor(3, 4, 2, 16, comm=False), "others-mean", torch.Generator())
    with pytest.raises(ValueError, match="needs at least 2 evaluation episodes"):
        received(actor, obs[:1], "others-shuffled")


@pytest.mark.parametrize("task", ["hc-k1", "hop", "sw-k0", "pp-0.5"])
def test_capture_video_frames_make_an_mp4_that_reads_back(task, tmp_path):
    """Every task family renders (MuJoCo's offscreen renderer, or predator-prey drawn) frames that change as the
    agents move, and write_video makes of them an mp4 that reads back frame by frame."""
    import imageio.v2 as imageio

    import envs

    env = envs.make(task, 1, seed=0, render=True)
    env.reset()
    frames, rng = [env.render()], np.random.default_rng(0)
    for _ in range(12):
        env.step(rng.uniform(-1, 1, (1, env.n_agents, env.act_dim)))
        frames.append(env.render())
    path = str(tmp_path / "videos" / "episode.mp4")
    b3c_coda.write_video(path, frames, task)
    written = [frame for frame in imageio.get_reader(path)]  # (list() asks the reader for a length it lacks)
    assert len(written) == len(frames) and written[0].shape == frames[0].shape == (*frames[0].shape[:2], 3)
    assert len({frame.tobytes() for frame in written}) > len(written) // 2  # the frames differ from one another


def test_evaluation_records_the_first_episode_only():
    """Predator-prey episodes are 50 steps: the first frame and one after each of its 49 steps before the last,
    after which the environment restarts (its frames would belong to another episode)."""
    torch.manual_seed(0)
    actor = b3c_coda.Actor(3, 16, 2, 16, comm=True)
    frames = []
    b3c_coda.evaluate(actor, "pp-0.5", 3, 0, torch.device("cpu"), frames=frames)
    assert len(frames) == 50
