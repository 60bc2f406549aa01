"""Behaviour of omiga_coda.py: the three losses by hand, the mixer, message gradients, the ablation, a
short run with reload."""

import csv
import math

import pytest
import torch

import data
from conftest import assert_reload_gives_identical_actions, run_warm
import omiga_coda


def test_losses_by_hand_with_clamp_and_shift():
    alpha, gamma = 2.0, 0.5
    w_target = torch.tensor([[1.0, 2.0]])  # (B=1, N=2)
    target_q = torch.tensor([[3.0, 30.0]])
    v = torch.tensor([[1.0, 1.0]], requires_grad=True)
    log_prob = torch.tensor([[-1.0, -2.0]])
    q_tot, target_v_tot = torch.tensor([4.0]), torch.tensor([6.0])
    reward, done = torch.tensor([1.0]), torch.tensor([0.0])
    q_loss = omiga_coda.q_objective(q_tot, reward, done, target_v_tot, gamma)
    z = omiga_coda.weighted_advantage(target_q, v, w_target, alpha)
    v_loss, policy_loss = omiga_coda.v_objective(z, v, w_target, alpha), omiga_coda.policy_objective(z, log_prob)
    assert q_loss.item() == pytest.approx((4.0 - (1 + 0.5 * 6.0)) ** 2)  # = 0
    z = [1.0 * (3 - 1) / 2, min(2.0 * (30 - 1) / 2, 10.0)]  # [1, 29 clamped to 10]
    max_z = max(max(z), -1.0)
    v_by_hand = (
        math.exp(z[0] - max_z)
        + math.exp(-max_z) * 1.0 * 1 / 2
        + math.exp(z[1] - max_z)
        + math.exp(-max_z) * 2.0 * 1 / 2
    ) / 2
    assert v_loss.item() == pytest.approx(v_by_hand, rel=1e-6)
    assert policy_loss.item() == pytest.approx(-(math.exp(z[0]) * -1.0 + math.exp(z[1]) * -2.0) / 2, rel=1e-6)
    v_loss.backward()
    assert v.grad[0, 1] == pytest.approx(math.exp(-max_z) * 2.0 / 2 / 2)  # clamped z: only the linear term moves V


def test_max_z_floor_when_all_z_negative():
    w = torch.ones(1, 2)
    z = omiga_coda.weighted_advantage(torch.tensor([[-10.0, -20.0]]), torch.zeros(1, 2), w, alpha=1.0)
    v_loss = omiga_coda.v_objective(z, torch.zeros(1, 2), w, alpha=1.0)
    assert v_loss.item() == pytest.approx((math.exp(-10 + 1) + math.exp(-10 + 1)) / 2)  # max_z = -1, z clamped at -10


def test_mixer_weights_are_positive():
    mixer = omiga_coda.Mixer(n_agents=5, state_dim=7, hidden=16)
    w, b = mixer(torch.randn(64, 7) * 10)
    assert w.shape == (64, 5) and b.shape == (64,) and (w >= 0).all()


def test_log_prob_of_tanh_gaussian():
    actor = omiga_coda.Actor(n_agents=2, obs_dim=3, act_dim=1, hidden=16, comm=False)
    obs = torch.randn(4, 2, 3)
    mean, log_std = actor(obs)
    action = torch.tensor([0.3, -0.5, 0.9, 0.0]).view(4, 1, 1).expand(4, 2, 1)
    u = torch.atanh(action)
    expected = torch.distributions.Normal(mean, log_std.exp()).log_prob(u) - torch.log(1 - action**2)
    torch.testing.assert_close(actor.log_prob(obs, action, action_eps=1e-3), expected.sum(-1))


def test_actions_on_the_bound_are_scored_at_one_minus_action_eps():
    actor = omiga_coda.Actor(n_agents=2, obs_dim=3, act_dim=1, hidden=16, comm=False)
    obs = torch.randn(4, 2, 3)
    mean, log_std = actor(obs)
    bound = torch.tensor([1.0, -1.0, 1.0, -1.0]).view(4, 1, 1).expand(4, 2, 1)
    for action_eps in (1e-3, 1e-7):
        inside = bound * (1 - action_eps)
        u = torch.atanh(inside)  # +-3.8 for 1e-3, +-8.3 for 1e-7 (official OMIGA)
        expected = torch.distributions.Normal(mean, log_std.exp()).log_prob(u) - torch.log(1 - inside**2)
        torch.testing.assert_close(actor.log_prob(obs, bound, action_eps), expected.sum(-1))


def test_mean_is_clamped_and_its_gradient_stops_beyond_9():
    """Official OMIGA clamps the mean to [-9, 9]: a data action on the bound cannot pull a larger mean back."""
    actor = omiga_coda.Actor(n_agents=2, obs_dim=3, act_dim=1, hidden=16, comm=False)
    with torch.no_grad():
        actor.mean_log_std.weight.zero_()
        actor.mean_log_std.bias.copy_(torch.tensor([12.0, -1.0]))
    obs = torch.randn(4, 2, 3)
    assert torch.all(actor(obs)[0] == 9.0)
    actor.log_prob(obs, torch.ones(4, 2, 1), action_eps=1e-7).sum().backward()
    assert actor.mean_log_std.bias.grad[0] == 0 and actor.mean_log_std.bias.grad[1] != 0


def make_learner(tiny_hck1, comm=True):
    args = omiga_coda.Args(task="hc-k1", dataset=tiny_hck1, comm=comm, hidden=32)
    torch.manual_seed(0)
    return omiga_coda.OMIGA(args, 6, 4, 1, 17, torch.device("cpu")), data.ReplayBuffer(data.load_npz(tiny_hck1))


def test_policy_loss_reaches_other_agents_messages(tiny_hck1):
    learner, buffer = make_learner(tiny_hck1)
    batch = buffer.sample(32)
    obs = batch["obs"].clone().requires_grad_(True)
    log_prob = learner.actor.log_prob(obs, batch["action"], learner.args.action_eps)
    (-log_prob[:, 3].mean()).backward()  # agent j = 3's policy loss
    assert obs.grad[:, [0, 1, 2, 4, 5]].abs().sum() > 0  # through agent i's message encoder
    assert learner.actor.comm.message.weight.grad.abs().sum() > 0


def official_iteration(learner, batch, alpha=10.0, gamma=0.99, tau=0.005, action_eps=1e-3, clip=1.0):
    """OMIGA's iteration as the official code orders it (policy, Q, V, then the targets), written out with its
    own formulas and one autograd call per network."""
    actor, values, mixer = learner.actor, learner.values, learner.mixer
    ids = torch.eye(6).expand(len(batch["obs"]), -1, -1)
    with torch.no_grad():
        w_t = mixer_weights(learner.target_mixer, batch["state"])[0]
        q_t = learner.target_values.q(torch.cat([batch["obs"], batch["action"], ids], -1))[..., 0]
        next_w, next_b = mixer_weights(learner.target_mixer, batch["next_state"])
        next_v = (next_w * learner.target_values.v(torch.cat([batch["next_obs"], ids], -1))[..., 0]).sum(-1) + next_b
    v = values.v(torch.cat([batch["obs"], ids], -1))[..., 0]
    z = torch.clamp((w_t * q_t - w_t * v) / alpha, -10, 10)
    mean, log_std = actor(batch["obs"])
    a = batch["action"].clamp(-1 + action_eps, 1 - action_eps)
    log_prob = (torch.distributions.Normal(mean, log_std.exp()).log_prob(torch.atanh(a)) - torch.log(1 - a**2)).sum(-1)
    policy_loss = -(torch.exp(z.detach()) * log_prob).mean()
    w, b = mixer_weights(mixer, batch["state"])
    q_loss = (
        (
            (w * values.q(torch.cat([batch["obs"], batch["action"], ids], -1))[..., 0]).sum(-1)
            + b
            - batch["reward"]
            - gamma * (1 - batch["done"]) * next_v
        )
        ** 2
    ).mean()
    max_z = max(z.max().item(), -1.0)
    v_loss = (torch.exp(z - max_z) + math.exp(-max_z) * w_t * v / alpha).mean()
    for loss, optimizer, parameters in [
        (policy_loss, learner.actor_optimizer, list(actor.parameters())),
        (q_loss, learner.q_optimizer, [*values.q.parameters(), *mixer.parameters()]),
        (v_loss, learner.v_optimizer, list(values.v.parameters())),
    ]:
        for p, g in zip(parameters, torch.autograd.grad(loss, parameters, retain_graph=True)):
            p.grad = g
        torch.nn.utils.clip_grad_norm_(parameters, clip)
        optimizer.step()
    with torch.no_grad():
        for target, source in ((learner.target_values, values), (learner.target_mixer, mixer)):
            for t, s in zip(target.parameters(), source.parameters()):
                t.mul_(1 - tau).add_(tau * s)


def mixer_weights(mixer, state):
    h = torch.relu(mixer.body[0](state))
    return mixer.weights(h).abs(), mixer.bias(h)[..., 0]


def test_one_iteration_equals_the_official_order_written_out(tiny_hck1):
    learner, buffer = make_learner(tiny_hck1)
    official, _ = make_learner(tiny_hck1)
    for _ in range(3):
        batch = buffer.sample(32)
        learner.update(batch)
        official_iteration(official, batch)
    for name in ("actor", "values", "mixer", "target_values", "target_mixer"):
        for (key, a), b in zip(
            getattr(learner, name).state_dict().items(), getattr(official, name).state_dict().values()
        ):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=f"{name}.{key}")


def test_no_comm_has_no_communication_parameters():
    actor = omiga_coda.Actor(6, 4, 1, 64, comm=False)
    assert actor.comm is None and actor.policy_layer.in_features == 64
    assert not [n for n, _ in actor.named_parameters() if "comm" in n or "message" in n]


def test_checkpoint_reload_gives_identical_actions(tiny_hck1, tmp_path):
    learner, buffer = make_learner(tiny_hck1)
    assert_reload_gives_identical_actions(omiga_coda, learner, buffer, str(tmp_path / "model.pt"))


@pytest.mark.parametrize("comm", ["--comm", "--no-comm"])
def test_short_run_is_finite_and_reloads(tiny_hck1, tmp_path, comm):
    (code, _, err), (reload_code, reload, _) = run_warm(
        "omiga_coda.py",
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
                    "--threads",
                    "1",
                    "--run-name",
                    "s",
                ],
                None,
            ],
            [[str(tmp_path / "runs" / "s" / "model.pt"), "--eval-episodes", "2", "--threads", "1"], None,
             "messages.py"],
        ],
        tmp_path,
    )
    assert code == 0 and reload_code == 0, err
    with open(tmp_path / "runs" / "s" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    assert all(math.isfinite(float(r[k])) for r in rows for k in ("policy_loss", "q_loss", "v_loss"))
    assert f"return {float(rows[-1]['eval_return_mean']):.1f}" in reload  # the reloaded actor takes the same actions


def test_bad_action_eps_is_refused_before_any_work(tmp_path):
    refused = run_warm(
        "omiga_coda.py",
        [[["--task", "hc-k1", "--dataset", "e", "--action-eps", action_eps], None] for action_eps in ("0", "1e-8")],
        tmp_path,
    )
    for (code, _, err), action_eps in zip(refused, (0.0, 1e-8)):
        assert code != 0 and f"--action-eps {action_eps}: must lie in (0, 1)" in err, err
    assert not (tmp_path / "runs").exists()
