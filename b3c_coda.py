"""FACMAC+B3C with CODA's attentional communication, one file (MIT licence). Docs: docs/b3c_coda.md.
Papers: CODA, "Learning Communication in Offline Multi-Agent Reinforcement Learning" (section 3.2); B3C, Kim &
Sycara 2025, https://arxiv.org/abs/2501.18138; FACMAC, Peng et al. 2021. Official code of B3C:
https://github.com/wjkim1202/B3C_OfflineMARL.

    python b3c_coda.py --task hc-k1 --dataset e-m2             # FACMAC+B3C+CODA
    python b3c_coda.py --task hc-k1 --dataset e-m2 --no-comm   # FACMAC+B3C, everything else identical

Decentralised tanh-Gaussian actors (one network shared by the agents, with a one-hot agent id) learn
from an offline dataset with a behaviour-cloning term and a critic-clipped, normalised Q objective.
With communication, every agent encodes its observation, sends a message d_k = 8 wide, and acts on
its own encoding and the attention over all agents' messages. No messages exist in the data: the
communication is trained only through the actor objective (Eq. 7). The critic never sees messages.

The run's record (runs/<run>/: metrics, checkpoints, TensorBoard, W&B) is record.py's; what the trained messages
carry (ablations, attention maps, probes) is messages.py's.
"""

import os
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

import data
import envs
import record

SCRIPT = os.path.basename(__file__)  # a copy under another name records, resumes and is analysed as itself


@dataclass
class Args:
    # the algorithm
    alpha: float | None = None
    """RL coefficient of Eq. 4 / 7 (default: paper Table 2 for the task and dataset)"""
    clip_m: float | None = None
    """critic clip R* = M x the dataset's largest episode return, Eq. 3 (default: paper Table 2)"""
    beta: float = 1.0
    """behaviour-cloning coefficient of Eq. 4 / 7"""
    iterations: int = 1_000_000
    """training iterations (one actor and one critic update each)"""
    batch_size: int = 128
    """transitions per iteration"""
    learning_rate: float = 5e-4
    """Adam learning rate of the actor and the critic"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """soft update rate of the target critic and mixer"""
    grad_clip: float = 1.0
    """gradient norm clip"""
    hidden: int = 256
    """width of the actor and critic layers"""
    mixer_embed: int = 32
    """embedding width of the QMIX-style mixer"""
    message_dim: int = 8
    """d_k, the width of every agent's message (paper appendix A)"""
    heads: int = 1
    """attention heads over the messages (Eq. 5 is one head of width d_k)"""

    # the run
    task: str = "hc-k1"
    """task name of envs.py (hop, ant, hc, hc-k0, hc-k1, sw-k0, pp-0.5, ...)"""
    dataset: str = "e-m2"
    """quality (e, m, mr, m1, m2), mixture (me, e-m1, e-m2, m1-m2, e-m), a .npz / .hdf5 file or a <name>.vlt/<uid>"""
    comm: bool = True
    """learn communication (CODA); --no-comm trains plain FACMAC+B3C"""
    self_only: bool = False
    """the control of CODA: the same actor, but each agent's attention reads only its own message (Eq. 5 masked to
    the diagonal), so nothing of the other agents reaches it; runs are named b3c_coda_self__..."""
    seed: int = 0
    """seed of the network initialisation, the batch sampling and the evaluation environments"""
    eval_every: int = 50_000
    """iterations between evaluations"""
    eval_episodes: int = 0
    """evaluation episodes run in parallel (0: 32 for MaMuJoCo, 100 for predator-prey)"""
    log_every: int = 1000
    """iterations between progress lines, metric rows and checkpoints"""
    dataset_episodes: int | None = None
    """episodes per base quality when the dataset is built (default: data.default_episodes)"""
    obs_convention: Literal["raw", "omiga"] = "raw"
    """fully observable tasks: raw (every agent observes the state) or omiga (z-scored concat(state, one_hot(i)),
    the official codes' observation); published OMIGA files always use omiga"""
    time_limits_terminal: bool = False
    """treat every episode end as terminal, time limits included, as the official loaders do (default: bootstrap
    through time limits)"""
    device: str = "auto"
    """cpu, cuda, or auto (cuda when available)"""
    threads: int = 0
    """torch CPU threads (0: torch's default, one per core)"""
    torch_deterministic: bool = True
    """sets torch.backends.cudnn.deterministic (as CleanRL); the CPU path is deterministic either way"""
    run_name: str = ""
    """folder under runs/ (default b3c_coda__<task>__<dataset>__<seed>; b3c__... with --no-comm, b3c_coda_self__...
    with --self-only)"""
    resume: bool = False
    """continue training from runs/<run>/checkpoint.pt"""
    save_model: bool = True
    """write runs/<run>/model.pt (weights, args, dataset statistics) at every evaluation"""
    capture_video: bool = False
    """an mp4 of the first episode of the final evaluation under runs/<run>/videos/"""
    track: bool = False
    """log the run to Weights & Biases: its config, and every logged row under the TensorBoard tags"""
    wandb_project_name: str = "coda"
    """the W&B project of --track"""
    wandb_entity: str | None = None
    """the W&B entity (team) of --track (default: your own)"""
    benchmark: bool = False
    """time the update alone (sampling + one training iteration) at the task's sizes on random data, and exit"""


# paper Table 2: (alpha, M) of FACMAC+B3C+CODA per task family and dataset
PAPER_ALPHA_M = {
    # Hopper and Ant medium-replay: the text says M = 1 everywhere except Ant medium-replay, while Table 2 shows
    # M = 0.1 for Hopper medium-replay and 1 for Ant's; we follow the table in both
    "hop": {"e": (16, 1), "m": (8, 1), "mr": (0.25, 0.1), "me": (1, 1)},
    "ant": {"e": (1, 1), "m": (1, 1), "mr": (1, 1), "me": (0.5, 1)},
    "hc": {"e": (16, 1), "m": (16, 1), "mr": (16, 1), "me": (16, 1)},
    "hc-k0": {"e": (1, 1), "m1": (1, 1), "m2": (8, 1), "e-m1": (1, 1), "e-m2": (0.5, 1), "m1-m2": (1, 1)},
    "hc-k1": {"e": (1, 1), "m1": (4, 1), "m2": (4, 1), "e-m1": (1, 1), "e-m2": (4, 1), "m1-m2": (8, 1)},
    "sw-k0": {"e": (1, 1), "m1": (1, 1), "m2": (1, 1), "e-m1": (4, 1), "e-m2": (1, 1), "m1-m2": (0.5, 1)},
    "pp": {"e": (8, 1), "m": (8, 1), "e-m": (8, 1)},  # Table 2's expert, medium1 and expert-medium1
}


def paper_alpha_m(task: str, dataset: str) -> tuple[float, float] | None:
    family = "pp" if task.startswith("pp-") else task
    return PAPER_ALPHA_M.get(family, {}).get(dataset)


class Communication(nn.Module):
    """CODA's communication policy: messages c^i = f_c(e^i), self-attention over the N agents' messages
    (Eq. 5), then a residual connection and layer norm. Agents are a tensor dimension."""

    def __init__(self, encoding_dim: int, message_dim: int, heads: int, self_only: bool = False):
        super().__init__()
        self.message = nn.Linear(encoding_dim, message_dim)  # f_c
        self.query_key_value = nn.Linear(message_dim, 3 * message_dim, bias=False)  # W_q, W_k, W_v side by side
        self.norm = nn.LayerNorm(message_dim)
        self.heads = heads
        self.self_only = self_only  # the control (--self-only): agent i attends only to its own message c^i

    def forward(self, encoding: torch.Tensor) -> torch.Tensor:  # (B, N, encoding_dim) -> (B, N, d_k)
        c = self.message(encoding)  # (B, N, d_k) every agent's message
        B, N, d_k = c.shape
        q_k_v = self.query_key_value(c).view(B, N, 3, self.heads, d_k // self.heads)
        q, k, v = q_k_v.permute(2, 0, 3, 1, 4)  # each (B, heads, N, d_k / heads)
        # Eq. 5: softmax(Q K^T / sqrt(d_k)) V over the agents (with --heads > 1, each head scaled by sqrt(d_k / heads)).
        # The control's mask keeps only the diagonal: agent i's weight on its own c^i is 1, on every other agent's 0.
        only_own = torch.eye(N, dtype=torch.bool, device=c.device) if self.self_only else None
        attended = F.scaled_dot_product_attention(q, k, v, attn_mask=only_own)
        return self.norm(c + attended.transpose(1, 2).reshape(B, N, d_k))  # residual connection and layer norm


class Actor(nn.Module):
    """Shared tanh-Gaussian policy. Agent i encodes (o^i, one_hot(i)) to e^i; the policy head acts on e^i,
    and with communication on e^i and the attention output over all agents' messages."""

    def __init__(self, n_agents, obs_dim, act_dim, hidden, comm: bool, message_dim=8, heads=1, self_only=False):
        super().__init__()
        self.register_buffer("agent_ids", torch.eye(n_agents))
        self.encoder = nn.Sequential(nn.Linear(obs_dim + n_agents, hidden), nn.ReLU())  # f
        self.comm = Communication(hidden, message_dim, heads, self_only) if comm else None
        self.policy_layer = nn.Linear(hidden + (message_dim if comm else 0), hidden)  # on [e^i, attention output]
        self.mean_log_std = nn.Linear(hidden, 2 * act_dim)  # the mean and log-std heads side by side

    def forward(self, obs):  # (B, N, obs_dim) -> mean, log_std of the pre-tanh Gaussian, (B, N, act_dim)
        e = self.encoder(torch.cat([obs, self.agent_ids.expand(obs.shape[0], -1, -1)], -1))  # (B, N, hidden)
        h = self.policy_layer(torch.cat([e, self.comm(e)], -1) if self.comm is not None else e)  # pi^i(a^i | o^i, m)
        mean, log_std = self.mean_log_std(F.relu(h)).chunk(2, -1)
        return mean, log_std.clamp(-5, 2)

    def sample(self, obs):
        """Reparameterised tanh-Gaussian sample (training)."""
        mean, log_std = self(obs)
        return torch.tanh(mean + log_std.exp() * torch.randn_like(mean))

    def act(self, obs):
        """Deterministic action tanh(mean) (evaluation)."""
        return torch.tanh(self(obs)[0])


class Critic(nn.Module):
    """Shared per-agent Q(o^i, a^i, id) and FACMAC's non-monotonic QMIX mixer on the state."""

    def __init__(self, n_agents, obs_dim, act_dim, state_dim, hidden, embed):
        super().__init__()
        self.register_buffer("agent_ids", torch.eye(n_agents))
        self.q = nn.Sequential(nn.Linear(obs_dim + act_dim + n_agents, hidden), nn.ReLU(),
                               nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        # the hypernetworks' hidden width is FACMAC's and the official code's fixed 64 (hypernet_embed there)
        self.hyper_w1 = nn.Sequential(nn.Linear(state_dim, 64), nn.ReLU(), nn.Linear(64, n_agents * embed))
        self.hyper_b1 = nn.Linear(state_dim, embed)
        self.hyper_w_final = nn.Sequential(nn.Linear(state_dim, 64), nn.ReLU(), nn.Linear(64, embed))
        self.v = nn.Sequential(nn.Linear(state_dim, embed), nn.ReLU(), nn.Linear(embed, 1))
        self.n_agents, self.embed = n_agents, embed

    def forward(self, state, obs, action):  # (B, S), (B, N, obs_dim), (B, N, act_dim) -> Q_tot(s, o, a), (B,)
        q = self.q(torch.cat([obs, action, self.agent_ids.expand(obs.shape[0], -1, -1)], -1))  # (B, N, 1) per agent
        w1 = self.hyper_w1(state).view(-1, self.n_agents, self.embed)  # no abs: non-monotonic
        hidden = F.elu((q * w1).sum(1) + self.hyper_b1(state))  # (B, embed)
        return (hidden * self.hyper_w_final(state)).sum(-1) + self.v(state).squeeze(-1)


def td_target(reward, done, next_q, gamma, critic_clip):
    """Eq. 3: y = r + gamma (1 - d) min(Q'_tot(s', o', a'), R*), R* = M max_d sum_t r_{d,t}."""
    return reward + gamma * (1 - done) * next_q.clamp(max=critic_clip)


def actor_objective(q_policy, q_data, policy_action, data_action, alpha, beta):
    """Eq. 4 / 7 as a loss: -w Q_tot(s, o, pi(o, m)) + beta BC, with w = alpha / mean|Q_tot(s, o, a)| held
    constant. The BC term (pi^i(o^i, m) - a^i)^2 is averaged over agents and action dimensions, as the
    official code computes it: Table 2's alpha values are on that scale. Returns the loss and the BC term."""
    w = alpha / q_data.abs().mean().detach()
    bc = ((policy_action - data_action) ** 2).mean()
    return -w * q_policy.mean() + beta * bc, bc


def soft_update(target: nn.Module, source: nn.Module, tau: float):
    """Polyak averaging of the target network towards its source, t <- t + tau (s - t)."""
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters()):
            t.lerp_(s, tau)


class B3C:
    """The networks, optimisers and one training iteration of FACMAC+B3C(+CODA)."""

    metrics = ("critic_loss", "actor_loss", "bc_loss", "q_data", "q_policy")

    def __init__(self, args: Args, n_agents, obs_dim, act_dim, state_dim, device, alpha: float, critic_clip: float):
        self.args, self.alpha, self.critic_clip = args, alpha, critic_clip
        self.actor = Actor(n_agents, obs_dim, act_dim, args.hidden, args.comm, args.message_dim, args.heads,
                           args.self_only).to(device)
        self.critic = Critic(n_agents, obs_dim, act_dim, state_dim, args.hidden, args.mixer_embed).to(device)
        self.target_critic = Critic(n_agents, obs_dim, act_dim, state_dim, args.hidden, args.mixer_embed).to(device)
        self.target_critic.load_state_dict(self.critic.state_dict())
        self.target_critic.requires_grad_(False)
        # fused=True: one kernel for all parameters, the same arithmetic as Adam's loop over them
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.learning_rate, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=args.learning_rate, fused=True)
        self.networks = (self.actor, self.critic)  # what the divergence check inspects

    def update(self, batch):
        """One iteration in the official order: a' drawn from the actor as it is at the start; the actor step
        (Eq. 7) through the critic as it is at the start; the critic step (Eq. 3); the soft update of the
        target critic. Returns the metrics, detached.

        The batch (data.ReplayBuffer.sample): state and next_state (B, S), obs and next_obs (B, N, obs_dim), action
        (B, N, act_dim) in [-1, 1], reward (B,), done (B,): 1 where the next state is terminal, 0 at a time limit
        (the target bootstraps through it unless --time-limits-terminal)."""
        args = self.args
        policy_action = self.actor.sample(batch["obs"])  # pi(o, m), reparameterised: Eq. 7's gradient flows through
        with torch.no_grad():
            next_action = self.actor.sample(batch["next_obs"])  # a' ~ pi(o', m'), before the actor moves
            next_q = self.target_critic(batch["next_state"], batch["next_obs"], next_action)
            y = td_target(batch["reward"], batch["done"], next_q, args.gamma, self.critic_clip)

        q_data = self.critic(batch["state"], batch["obs"], batch["action"])  # Q_tot(s, o, a) of the data
        q_policy = self.critic(batch["state"], batch["obs"], policy_action)  # Q_tot(s, o, pi(o, m))
        actor_loss, bc = actor_objective(q_policy, q_data, policy_action, batch["action"], self.alpha, args.beta)
        self.actor_optimizer.zero_grad()
        actor_loss.backward()  # through every agent's Q into every agent's message encoder
        nn.utils.clip_grad_norm_(self.actor.parameters(), args.grad_clip)
        self.actor_optimizer.step()

        critic_loss = F.mse_loss(q_data, y)  # Eq. 3
        self.critic_optimizer.zero_grad()  # also drops the gradient the actor loss left in the critic
        critic_loss.backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), args.grad_clip)
        self.critic_optimizer.step()

        soft_update(self.target_critic, self.critic, args.tau)
        return {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach(), "bc_loss": bc.detach(),
                "q_data": q_data.detach().mean(), "q_policy": q_policy.detach().mean()}

    def state_dict(self):
        return {name: getattr(self, name).state_dict() for name in
                ("actor", "critic", "target_critic", "actor_optimizer", "critic_optimizer")}

    def load_state_dict(self, state):
        for name, value in state.items():
            getattr(self, name).load_state_dict(value)


def argument_problems(args: Args) -> list[str]:
    """The bad arguments of FACMAC+B3C, one line each naming it, its value and what is allowed (record.py
    checks the arguments both scripts share)."""
    problems = []
    if args.alpha is not None and args.alpha < 0:
        problems.append(f"--alpha {args.alpha}: must be non-negative (or left out for Table 2's)")
    if args.clip_m is not None and args.clip_m < 0:
        problems.append(f"--clip-m {args.clip_m}: must be non-negative (or left out for Table 2's)")
    if args.beta < 0:
        problems.append(f"--beta {args.beta}: must be non-negative")
    if args.mixer_embed < 1:
        problems.append(f"--mixer-embed {args.mixer_embed}: must be at least 1")
    return problems


def make_learner(args: Args, n_agents, obs_dim, act_dim, state_dim, device, buffer: data.ReplayBuffer):
    """FACMAC+B3C(+CODA) with Table 2's alpha and M unless given; also returns what was in effect."""
    chosen = paper_alpha_m(args.task, args.dataset)
    alpha = args.alpha if args.alpha is not None else (chosen[0] if chosen else 1.0)
    clip_m = args.clip_m if args.clip_m is not None else (chosen[1] if chosen else 1.0)
    source = "given" if args.alpha is not None else ("paper Table 2" if chosen else "default: not in Table 2")
    critic_clip = clip_m * buffer.return_max  # R* of Eq. 3
    print(f"alpha {alpha} ({source}), M {clip_m}, R* = M x max return = {critic_clip:.1f}")
    learner = B3C(args, n_agents, obs_dim, act_dim, state_dim, device, alpha, critic_clip)
    return learner, {"alpha": alpha, "alpha_source": source, "clip_m": clip_m, "critic_clip": critic_clip}


OFFICIAL_MIXER_INPUT = "agent 0's z-scored concat(state, one_hot(0))"


def official_mixer_input(obs: np.ndarray) -> np.ndarray:
    """What official FACMAC+B3C's mixer sees in OMIGA's observation convention: agent 0's z-scored
    concat(state, one_hot(0)), (R, S + N), in place of the raw state."""
    return np.ascontiguousarray(obs[:, 0])


def evaluate(actor, task, episodes, seed, device, obs_convention="raw", frames=None, gamma=0.99):
    """Mean and std of the deterministic return over `episodes` episodes run in parallel, and the mean over every
    step they ran of the discounted return-to-go G_t = sum_k gamma^k r_{t+k}, the value that the critic's Q
    estimates (cut short in an episode's last steps by its time limit). One forward pass per step for all
    environments and agents, messages exchanged every step. The environments are seeded apart from every dataset
    rollout (envs.evaluation_seed). `obs_convention`: the one the actor was trained in. A list as `frames`
    receives the RGB frames of the first episode."""
    env = envs.make(task, episodes, seed=envs.evaluation_seed(seed), render=frames is not None)
    obs, state = env.reset()
    returns, done = np.zeros(episodes), np.zeros(episodes, bool)
    rewards, running = [], []  # each step's rewards, and which episodes ran it
    if frames is not None:
        frames.append(env.render())
    while not done.all():
        if obs_convention != "raw":  # the published data's: omiga_obs of the state, as the official code
            obs = data.observation(state, env.n_agents, obs_convention)
        with torch.no_grad():
            action = actor.act(torch.as_tensor(obs, device=device)).cpu().numpy()
        obs, state, reward, terminated, truncated, _ = env.step(action)
        if frames is not None and not (done[0] or terminated[0] or truncated[0]):  # at its end it restarts
            frames.append(env.render())
        returns += reward * ~done
        rewards.append(reward * ~done)
        running.append(~done)
        done |= terminated | truncated
    env.close()
    to_go, values = np.zeros(episodes), []
    for reward, ran in zip(reversed(rewards), reversed(running)):
        to_go = reward + gamma * to_go  # G_t = r_t + gamma G_{t+1}, from the last step back
        values.append(to_go[ran])
    return float(returns.mean()), float(returns.std()), float(np.concatenate(values).mean())


def main(args: Args):
    """Train on --dataset, evaluating every --eval-every iterations; the record goes to runs/<run>/ (record.py)."""
    run = record.Run(SCRIPT, args, args.run_name or record.default_run_name(SCRIPT, args))
    if run.finished:
        return
    device = record.choose_device(args.device)
    dataset = run.load_dataset()
    obs_convention = dataset.info.get("obs_convention", "raw")  # published OMIGA files: "omiga"
    if obs_convention != "raw":  # as the official code: the mixer sees the agents' z-scored vectors, not the state
        dataset.state = official_mixer_input(dataset.obs)
    dataset_card = data.card(dataset) | {"task": args.task, "dataset": args.dataset,
                                         "fingerprint": data.fingerprint(dataset)}
    (_, N, obs_dim), act_dim, state_dim = dataset.obs.shape, dataset.action.shape[-1], dataset.state.shape[-1]
    torch.manual_seed(args.seed)  # after the dataset: a run that rolls it out starts as one that reads it
    buffer = data.ReplayBuffer(dataset, device, seed=args.seed, time_limits_terminal=args.time_limits_terminal)
    print(f"dataset {args.task} {args.dataset}: {len(buffer.transitions):,} transitions, "
          f"return mean {buffer.return_mean:.1f}, max {buffer.return_max:.1f}")
    learner, in_effect = make_learner(args, N, obs_dim, act_dim, state_dim, device, buffer)
    episodes = record.evaluation_episodes(args.eval_episodes, args.task)
    in_effect |= {"eval_episodes": episodes, "obs_convention": obs_convention,
                  "mixer_input": "the state" if obs_convention == "raw" else OFFICIAL_MIXER_INPUT,
                  "time_limits_terminal": args.time_limits_terminal}
    run.start(learner, buffer, dataset_card, in_effect, dataset.info.get("built", False),
              model={"n_agents": N, "obs_dim": obs_dim, "act_dim": act_dim, "obs_convention": obs_convention,
                     "dataset_return_mean": buffer.return_mean})
    del dataset

    for iteration in range(run.iteration + 1, args.iterations + 1):
        metrics = learner.update(buffer.sample(args.batch_size))
        if not run.add(iteration, metrics):  # True every --log-every iterations, and at evaluations
            continue
        evaluation = frames = None
        if run.evaluates(iteration):
            frames = [] if args.capture_video and iteration == args.iterations else None
            evaluation = evaluate(learner.actor, args.task, episodes, args.seed, device, obs_convention, frames,
                                  gamma=args.gamma)
        run.log(iteration, evaluation, frames)  # metrics.csv, TensorBoard, W&B, model.pt, checkpoint.pt
    run.finish()


if __name__ == "__main__":
    args = tyro.cli(Args)
    record.set_up_torch(args)
    record.check_arguments(args, argument_problems(args))
    if args.benchmark:
        record.benchmark(args, make_learner)
    else:
        main(args)
