"""Behaviour of b3c_coda.py: losses against hand computations, message gradients, the ablation, a short
training run, checkpoint reload, and bad arguments."""

import csv
import json
import math
import os

import pytest
import torch

import b3c_coda
import data
from conftest import assert_reload_gives_identical_actions, run_warm


def test_td_target_clips_and_masks():
    reward, done = torch.tensor([1.0, 1.0, 2.0]), torch.tensor([0.0, 0.0, 1.0])
    next_q = torch.tensor([10.0, 500.0, 500.0])
    y = b3c_coda.td_target(reward, done, next_q, gamma=0.9, critic_clip=100.0)
    torch.testing.assert_close(y, torch.tensor([1 + 0.9 * 10, 1 + 0.9 * 100, 2.0]))


def test_actor_objective_by_hand():
    q_policy, q_data = torch.tensor([2.0, 4.0]), torch.tensor([-1.0, 3.0])  # mean |Q(s, o, a)| = 2
    policy = torch.tensor([[[0.5], [0.0]], [[1.0], [-1.0]]])  # (B=2, N=2, act=1)
    actions = torch.tensor([[[0.0], [0.0]], [[0.0], [0.0]]])
    loss, bc = b3c_coda.actor_objective(q_policy, q_data, policy, actions, alpha=4.0, beta=0.5)
    # w = 4 / 2 = 2; -w mean(Q_pi) = -2 * 3 = -6; BC = mean over batch, agents and action dimensions of
    # (0.25, 0, 1, 1) = 0.5625 (the official scale; the sum over agents would give 1.125)
    assert bc.item() == pytest.approx(0.5625)
    assert loss.item() == pytest.approx(-6 + 0.5 * 0.5625)


def test_messages_carry_other_agents_observations():
    """With communication agent j's action depends on agent i's observation (gradients reach agent i's
    message encoder through j's loss); without it, it does not."""
    torch.manual_seed(0)
    for comm in (True, False):
        actor = b3c_coda.Actor(n_agents=4, obs_dim=3, act_dim=2, hidden=32, comm=comm)
        obs = torch.randn(5, 4, 3, requires_grad=True)
        actor.act(obs)[:, 2].sum().backward()  # agent j = 2's loss
        from_others = obs.grad[:, [0, 1, 3]].abs().sum().item()
        assert (from_others > 0) == comm
        if comm:
            assert actor.comm.message.weight.grad.abs().sum() > 0  # f_c learns from agent j's objective


def test_no_comm_is_the_same_actor_without_the_message_path():
    with_comm = b3c_coda.Actor(6, 4, 1, 64, comm=True)
    without = b3c_coda.Actor(6, 4, 1, 64, comm=False)
    assert not [name for name, _ in without.named_parameters() if "comm" in name or "message" in name]
    shared = {name for name, _ in without.named_parameters()}
    assert shared <= {name for name, _ in with_comm.named_parameters()}
    assert without.policy_layer.in_features == 64 and with_comm.policy_layer.in_features == 64 + 8  # [e^i, m]


def make_learner(tiny_hck1, comm=True):
    args = b3c_coda.Args(task="hc-k1", dataset=tiny_hck1, comm=comm, hidden=32)
    torch.manual_seed(0)
    return b3c_coda.B3C(args, 6, 4, 1, 17, torch.device("cpu"), 1.0, 1e9), data.ReplayBuffer(data.load_npz(tiny_hck1))


def official_iteration(learner, batch, beta=1.0, gamma=0.99, tau=0.005, clip=1.0):
    """FACMAC+B3C's iteration as the official code orders it, written out with its own formulas: a' drawn from
    the actor at the start, the actor's gradient of Eq. 7 alone, clipped, and its step; the critic's loss against
    the target from that a', clipped, and its step; the soft update."""
    actor, critic = learner.actor, learner.critic
    policy_action = actor.sample(batch["obs"])
    next_action = actor.sample(batch["next_obs"]).detach()
    with torch.no_grad():
        next_q = learner.target_critic(batch["next_state"], batch["next_obs"], next_action)
    y = batch["reward"] + gamma * (1 - batch["done"]) * torch.minimum(next_q, torch.tensor(learner.critic_clip))
    q_data = critic(batch["state"], batch["obs"], batch["action"])
    w = learner.alpha / q_data.abs().mean().item()
    bc = ((policy_action - batch["action"]) ** 2).mean()
    actor_loss = -w * critic(batch["state"], batch["obs"], policy_action).mean() + beta * bc
    actor_parameters = list(actor.parameters())
    for p, g in zip(actor_parameters, torch.autograd.grad(actor_loss, actor_parameters)):
        p.grad = g
    torch.nn.utils.clip_grad_norm_(actor_parameters, clip)
    learner.actor_optimizer.step()
    critic_parameters = list(critic.parameters())
    for p, g in zip(critic_parameters, torch.autograd.grad(((q_data - y) ** 2).mean(), critic_parameters)):
        p.grad = g
    torch.nn.utils.clip_grad_norm_(critic_parameters, clip)
    learner.critic_optimizer.step()
    with torch.no_grad():
        for t, s in zip(learner.target_critic.parameters(), critic_parameters):
            t.mul_(1 - tau).add_(tau * s)


def test_one_iteration_equals_the_official_order_written_out(tiny_hck1):
    learner, buffer = make_learner(tiny_hck1)
    official, _ = make_learner(tiny_hck1)
    learner.critic_clip = official.critic_clip = 30.0  # binds for some of the batch
    for _ in range(3):
        batch = buffer.sample(32)
        torch.manual_seed(5)
        learner.update(batch)
        torch.manual_seed(5)
        official_iteration(official, batch)
    for name in ("actor", "critic", "target_critic"):
        for (key, a), b in zip(
            getattr(learner, name).state_dict().items(), getattr(official, name).state_dict().values()
        ):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=f"{name}.{key}")


def read_metrics(run_dir):
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("comm", ["--comm", "--no-comm"])
def test_short_run_saves_and_reloads(tiny_hck1, tmp_path, comm):
    model = str(tmp_path / "runs" / "short" / "model.pt")
    picture = str(tmp_path / "attention.png")
    evaluations = tmp_path / "evaluations.json"
    (code, _, err), (evaluated_code, evaluated, evaluated_err), (map_code, _, map_err), (_, seed_1, _) = run_warm(
        "b3c_coda.py",
        [
            [
                [
                    "--task",
                    "hc-k1",
                    "--dataset",
                    tiny_hck1,
                    comm,
                    "--iterations",
                    "40",
                    "--log-every",
                    "10",
                    "--eval-every",
                    "40",
                    "--eval-episodes",
                    "2",
                    "--hidden",
                    "32",
                    "--run-name",
                    "short",
                    "--threads",
                    "1",
                ],
                None,
            ],
            [
                [
                    model,
                    "--eval-episodes",
                    "2",
                    "--messages",
                    "own",
                    "others-shuffled",
                    "--output",
                    str(evaluations),
                    "--noise-floor",
                    "1",
                    "--threads",
                    "1",
                ],
                None,
                "messages.py",
            ],
            [[model, "--eval-episodes", "2", "--attention-map", picture, "--threads", "1"], None, "messages.py"],
            [[model, "--eval-episodes", "2", "--seed", "1", "--threads", "1"], None, "messages.py"],
        ],
        tmp_path,
    )
    assert code == 0, err
    rows = read_metrics(tmp_path / "runs" / "short")
    assert all(math.isfinite(float(r[k])) for r in rows for k in b3c_coda.B3C.metrics)
    trained_return = float(rows[-1]["eval_return_mean"])
    assert f"messages own): return {trained_return:.1f}" in evaluated  # the reloaded actor takes the same actions
    if comm == "--comm":
        assert evaluated_code == 0 and "messages others-shuffled): return" in evaluated, evaluated_err
        written = json.load(open(evaluations))
        assert list(written["evaluations"]) == ["own", "others-shuffled"] and written["episodes"] == 2
        assert written["evaluations"]["own"]["return_mean"] == pytest.approx(trained_return, abs=0.05)
        (floor,) = written["noise_floor"]["own"]  # the own return on evaluation seed 1's episodes, as --seed 1 gives
        assert written["noise_floor"]["seeds"] == [1] and f"messages own): return {floor:.1f}" in seed_1
        assert map_code == 0 and open(picture, "rb").read(8) == b"\x89PNG\r\n\x1a\n", map_err
    else:
        assert evaluated_code != 0 and "does not communicate" in evaluated_err and not evaluations.exists()
        assert map_code != 0 and "does not communicate" in map_err and not os.path.exists(picture)
    card = json.load(open(tmp_path / "runs" / "short" / "dataset.json"))
    assert card["episodes"] == 4 and card["return_max"] == pytest.approx(
        data.card(data.load_npz(tiny_hck1))["return_max"]
    )


def test_checkpoint_reload_gives_identical_actions(tiny_hck1, tmp_path):
    learner, buffer = make_learner(tiny_hck1)
    assert_reload_gives_identical_actions(b3c_coda, learner, buffer, str(tmp_path / "model.pt"))


def test_paper_defaults():
    assert b3c_coda.paper_alpha_m("hc-k1", "e-m2") == (4, 1)
    assert b3c_coda.paper_alpha_m("hop", "mr") == (0.25, 0.1)
    assert b3c_coda.paper_alpha_m("pp-0.5", "e") == (8, 1)


def test_bad_arguments_fail_clearly(tiny_hck1, tmp_path):
    bad = [
        (["--task", "walker"], "unknown task 'walker'"),
        (["--task", "hop", "--dataset", tiny_hck1], "another task"),
        (["--task", "hc-k1", "--dataset", "expert"], "unknown dataset 'expert'"),
    ]
    failed = run_warm(
        "b3c_coda.py", [[args + ["--iterations", "1", "--threads", "1"], None] for args, _ in bad], tmp_path
    )
    for (code, _, err), (_, message) in zip(failed, bad):
        assert code != 0 and message in err, (message, err)


def test_communication_is_eq5_with_residual_and_layer_norm():
    torch.manual_seed(0)
    comm = b3c_coda.Communication(encoding_dim=5, message_dim=4, heads=1)
    e = torch.randn(3, 6, 5)  # (B, N, encoding)
    c = comm.message(e)
    W_q, W_k, W_v = comm.query_key_value.weight.split(4)
    Q, K, V = c @ W_q.T, c @ W_k.T, c @ W_v.T
    attention = torch.softmax(Q @ K.transpose(1, 2) / math.sqrt(4), dim=-1)  # (B, N, N), rows sum to one
    expected = torch.nn.functional.layer_norm(c + attention @ V, (4,), comm.norm.weight, comm.norm.bias)
    torch.testing.assert_close(comm(e), expected)
    permuted = comm(e[:, [2, 0, 1, 3, 4, 5]])  # attention is equivariant to the order of the agents
    torch.testing.assert_close(permuted, comm(e)[:, [2, 0, 1, 3, 4, 5]])
