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
"""

import csv
import fcntl
import io
import json
import math
import os
import platform
import subprocess
import time
import uuid
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

import data
import envs

SCRIPT, RUN_PREFIX = "b3c_coda.py", "b3c"  # this file, and the start of its run names

MessageAblation = Literal["own", "others-shuffled", "others-mean", "self-only", "output-shuffled", "output-mean"]


@dataclass
class Args:
    task: str = "hc-k1"
    """task name of envs.py (hop, ant, hc, hc-k0, hc-k1, sw-k0, pp-0.5, ...)"""
    dataset: str = "e-m2"
    """quality (e, m, mr, m1, m2), mixture (me, e-m1, e-m2, m1-m2, e-m), a .npz / .hdf5 file or a <name>.vlt/<uid>"""
    comm: bool = True
    """learn communication (CODA); --no-comm trains plain FACMAC+B3C"""
    seed: int = 0
    """seed of the network initialisation, the batch sampling and the evaluation environments"""
    device: str = "auto"
    """cpu, cuda, or auto (cuda when available)"""
    torch_deterministic: bool = True
    """sets torch.backends.cudnn.deterministic (as CleanRL); the CPU path is deterministic either way"""
    threads: int = 0
    """torch CPU threads (0: torch's default, one per core)"""
    track: bool = False
    """log the run to Weights & Biases: its config, and every logged row under the TensorBoard tags"""
    wandb_project_name: str = "coda"
    """the W&B project of --track"""
    wandb_entity: str | None = None
    """the W&B entity (team) of --track (default: your own)"""
    run_name: str = ""
    """folder under runs/ (default b3c_coda__<task>__<dataset>__<seed>, b3c__... with --no-comm)"""
    save_model: bool = True
    """write runs/<run>/model.pt (weights, args, dataset statistics) at every evaluation"""
    resume: bool = False
    """continue training from runs/<run>/checkpoint.pt"""
    eval_only: str = ""
    """path of a model.pt to load and evaluate, without training"""
    messages: tuple[MessageAblation, ...] = ("own",)
    """with --eval-only: what the agents hear, one evaluation for each value given. own: as trained;
    others-shuffled / others-mean / self-only: every agent keeps its own message and hears, from the other agents,
    what they send in another evaluation environment, their mean over the environments, or nothing;
    output-shuffled / output-mean: the whole output of the communication module (own message included) of another
    environment, or its mean"""
    eval_output: str = ""
    """with --eval-only: also write the evaluations (for each --messages value: return mean and std, normalised
    score) to this JSON file"""
    capture_video: bool = False
    """an mp4 of the first deterministic evaluation episode under <run>/videos/: with --eval-only (and its
    --messages), or of the final evaluation of a training run"""
    attention_map: str = ""
    """with --eval-only on a CODA actor: draw to this PNG the mean attention weight each agent puts on each agent's
    message over the evaluation (Eq. 5's softmax, own messages), and each agent's attention entropy"""
    benchmark: bool = False
    """time the update alone (sampling + one training iteration) at the task's sizes on random data, and exit"""

    # Algorithm specific arguments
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

    def __init__(self, encoding_dim: int, message_dim: int, heads: int):
        super().__init__()
        self.message = nn.Linear(encoding_dim, message_dim)  # f_c
        self.query_key_value = nn.Linear(message_dim, 3 * message_dim, bias=False)  # W_q, W_k, W_v side by side
        self.norm = nn.LayerNorm(message_dim)
        self.heads = heads

    def forward(self, encoding: torch.Tensor) -> torch.Tensor:  # (B, N, encoding_dim) -> (B, N, d_k)
        c = self.message(encoding)  # (B, N, d_k) every agent's message
        B, N, d_k = c.shape
        q_k_v = self.query_key_value(c).view(B, N, 3, self.heads, d_k // self.heads)
        q, k, v = q_k_v.permute(2, 0, 3, 1, 4)  # each (B, heads, N, d_k / heads)
        attended = F.scaled_dot_product_attention(q, k, v)  # Eq. 5: softmax(Q K^T / sqrt(d_k)) V, over all N agents
        return self.norm(c + attended.transpose(1, 2).reshape(B, N, d_k))  # residual connection and layer norm


class Actor(nn.Module):
    """Shared tanh-Gaussian policy. Agent i encodes (o^i, one_hot(i)) to e^i; the policy head acts on e^i,
    and with communication on e^i and the attention output over all agents' messages."""

    def __init__(self, n_agents, obs_dim, act_dim, hidden, comm: bool, message_dim=8, heads=1):
        super().__init__()
        self.register_buffer("agent_ids", torch.eye(n_agents))
        self.encoder = nn.Sequential(nn.Linear(obs_dim + n_agents, hidden), nn.ReLU())  # f
        self.comm = Communication(hidden, message_dim, heads) if comm else None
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
        self.args, self.device, self.alpha, self.critic_clip = args, device, alpha, critic_clip
        self.actor = Actor(n_agents, obs_dim, act_dim, args.hidden, args.comm, args.message_dim, args.heads).to(device)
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
        target critic. Returns the metrics, detached."""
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


def attend(comm, c: torch.Tensor, heard: torch.Tensor, self_only: bool = False) -> torch.Tensor:
    """Eq. 5 written out for evaluation: agent i's query c^i attends over the messages it hears, heard[:, i]
    (E, N receivers, N senders, d_k; its own on the diagonal), then the residual connection and layer norm.
    With heard[:, i, j] = c^j this is Communication.forward; self_only masks every sender but i itself."""
    E, N, d_k = c.shape
    heads, width = comm.heads, d_k // comm.heads
    W_q, W_k, W_v = comm.query_key_value.weight.split(d_k)
    q = (c @ W_q.T).view(E, N, heads, width)
    k, v = ((heard @ W.T).view(E, N, N, heads, width) for W in (W_k, W_v))
    scores = torch.einsum("eihd,eijhd->eihj", q, k) / math.sqrt(width)  # (E, N, heads, N senders)
    if self_only:
        scores = scores.masked_fill(~torch.eye(N, dtype=torch.bool, device=c.device)[None, :, None], float("-inf"))
    attended = torch.einsum("eihj,eijhd->eihd", scores.softmax(-1), v).reshape(E, N, d_k)
    return comm.norm(c + attended)


def derangement(n: int, generator: torch.Generator, device) -> torch.Tensor:
    """A random permutation of range(n) that moves every element (n >= 2)."""
    identity = torch.arange(n, device=device)
    while True:
        order = torch.randperm(n, generator=generator, device=device)
        if not (order == identity).any():
            return order


def replace_received_messages(actor, messages: str, generator: torch.Generator):
    """For evaluation: a forward hook on the actor's communication module that changes what the agents
    receive. The message ablation keeps every agent's own message c^i and replaces only what the others
    send: "others-shuffled" (the other agents' messages of another evaluation environment, a new
    derangement of the environments every step), "others-mean" (their mean over the environments),
    "self-only" (attention restricted to the agent itself: no one to listen to). "output-shuffled" and
    "output-mean" replace the module's whole output, own message included. Returns the hook's handle;
    None for "own"."""
    if messages == "own":
        return None
    if actor.comm is None:
        raise ValueError(f"--messages {messages}: this actor does not communicate (it was trained with --no-comm)")

    def replace(module, inputs, output):
        E = output.shape[0]
        if messages in ("others-shuffled", "output-shuffled") and E < 2:
            raise ValueError(f"--messages {messages} needs at least 2 evaluation episodes, one to borrow from")
        if messages == "output-mean":
            return output.mean(0, keepdim=True).expand_as(output)
        if messages == "output-shuffled":
            return output[torch.randperm(E, generator=generator, device=output.device)]
        c = module.message(inputs[0])  # (E, N, d_k) every agent's own message
        own = c[:, None].expand(-1, c.shape[1], -1, -1)  # heard[:, i, j] = c^j
        if messages == "self-only":
            return attend(module, c, own, self_only=True)
        others = c[derangement(E, generator, c.device)] if messages == "others-shuffled" else \
            c.mean(0, keepdim=True).expand_as(c)
        diagonal = torch.eye(c.shape[1], dtype=torch.bool, device=c.device)[None, :, :, None]
        return attend(module, c, torch.where(diagonal, own, others[:, None].expand_as(own)))

    return actor.comm.register_forward_hook(replace)


def attention_weights(comm, encoding: torch.Tensor) -> torch.Tensor:
    """Eq. 5's softmax(Q K^T / sqrt(d_k)) for the agents' own messages: (E, N receivers, N senders), averaged over
    the heads; row i is what agent i listens to."""
    c = comm.message(encoding)
    E, N, d_k = c.shape
    heads, width = comm.heads, d_k // comm.heads
    W_q, W_k, _ = comm.query_key_value.weight.split(d_k)
    q, k = ((c @ W.T).view(E, N, heads, width).transpose(1, 2) for W in (W_q, W_k))  # (E, heads, N, width)
    return (q @ k.transpose(-1, -2) / math.sqrt(width)).softmax(-1).mean(1)


def evaluate(actor, task, episodes, seed, device, obs_convention="raw", messages="own", attention=None, frames=None):
    """Mean and std of the deterministic return over `episodes` episodes run in parallel; one forward
    pass per step for all environments and agents, messages exchanged every step. The environments are
    seeded apart from every dataset rollout (envs.evaluation_seed). `obs_convention`: the one the actor was
    trained in; `messages`: what the agents hear (replace_received_messages; "own" as trained). A list as
    `attention` receives, every step, the attention weights of the episodes still running (attention_weights); a
    list as `frames`, the RGB frames of the first episode."""
    hook = replace_received_messages(actor, messages, torch.Generator(device).manual_seed(seed))
    encodings = []  # what the communication module gets each step, for the attention weights
    recorder = None if attention is None else actor.comm.register_forward_pre_hook(
        lambda module, inputs: encodings.append(inputs[0]))
    env = envs.make(task, episodes, seed=envs.evaluation_seed(seed), render=frames is not None)
    obs, state = env.reset()
    returns, done = np.zeros(episodes), np.zeros(episodes, bool)
    if frames is not None:
        frames.append(env.render())
    while not done.all():
        if obs_convention == "omiga":
            obs = data.omiga_obs(state, env.n_agents)
        with torch.no_grad():
            action = actor.act(torch.as_tensor(obs, device=device)).cpu().numpy()
            if attention is not None:
                attention.append(attention_weights(actor.comm, encodings.pop())[torch.as_tensor(~done)].cpu())
        obs, state, reward, terminated, truncated, _ = env.step(action)
        if frames is not None and not (done[0] or terminated[0] or truncated[0]):  # at its end it restarts
            frames.append(env.render())
        returns += reward * ~done
        done |= terminated | truncated
    env.close()
    for handle in (hook, recorder):
        if handle is not None:
            handle.remove()
    return float(returns.mean()), float(returns.std())


def argument_problems(args: Args) -> list[str]:
    """Every bad argument of a training run, one line each naming it, its value and what is allowed."""
    problems = common_argument_problems(args)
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


def train(args: Args):
    """Load the dataset, train, evaluate every --eval-every iterations, and keep the run's record in runs/<run>/.
    Each logged row writes, in this order, metrics.csv, model.pt (at evaluations) and checkpoint.pt: a run
    killed between two writes resumes from the previous checkpoint and rewrites the same rows."""
    run_dir = os.path.join("runs", args.run_name or f"{RUN_PREFIX}{'_coda' if args.comm else ''}__{args.task}__"
                                                     f"{os.path.basename(args.dataset)}__{args.seed}")
    lock = hold_run_lock(run_dir)  # noqa: F841 (held until this process ends)
    checkpoint_path, metrics_path = os.path.join(run_dir, "checkpoint.pt"), os.path.join(run_dir, "metrics.csv")
    checkpoint = open_checkpoint(checkpoint_path, args)
    if checkpoint is not None and checkpoint["iteration"] >= args.iterations:
        finish_run_record(run_dir, checkpoint["seconds"])  # in case the run was stopped just before it did
        print(f"{run_dir} is finished: its checkpoint is at iteration {checkpoint['iteration']:,}")
        return
    device = choose_device(args.device)
    env_sizes = envs.make(args.task, 1)
    N, act_dim, state_dim = env_sizes.n_agents, env_sizes.act_dim, env_sizes.state_dim
    episodes = evaluation_episodes(args.eval_episodes, args.task)
    try:
        dataset = data.load(args.task, args.dataset, args.dataset_episodes)
        if args.obs_convention == "omiga":
            dataset = data.with_omiga_obs(dataset, args.task)
    except (ValueError, FileNotFoundError) as error:
        raise SystemExit(f"error: {error}") from None
    dataset_built = dataset.info.get("built", False)  # rolled out by this process rather than read
    obs_convention, obs_dim = dataset.info.get("obs_convention", "raw"), dataset.obs.shape[-1]  # published: "omiga"
    if obs_convention == "omiga":  # as the official code: the mixer sees the agents' z-scored vectors, not the state
        dataset.state = official_mixer_input(dataset.obs)
        state_dim = dataset.state.shape[-1]
    dataset_card = data.card(dataset) | {"task": args.task, "dataset": args.dataset,
                                         "fingerprint": data.fingerprint(dataset)}
    if checkpoint is not None and checkpoint["dataset"] != dataset_card:
        raise SystemExit(f"--resume {run_dir}: " + other_dataset(run_dir, checkpoint["dataset"], dataset_card))
    torch.manual_seed(args.seed)  # here, after the dataset: a run that builds it starts as one that reads it
    np.random.seed(args.seed)
    buffer = data.ReplayBuffer(dataset, device, seed=args.seed, time_limits_terminal=args.time_limits_terminal)
    del dataset
    print(f"dataset {args.task} {args.dataset}: {len(buffer.transitions):,} transitions, "
          f"return mean {buffer.return_mean:.1f}, max {buffer.return_max:.1f}")
    learner, in_effect = make_learner(args, N, obs_dim, act_dim, state_dim, device, buffer)
    in_effect |= {"eval_episodes": episodes, "obs_convention": obs_convention,
                  "mixer_input": "the state" if obs_convention == "raw" else OFFICIAL_MIXER_INPUT,
                  "time_limits_terminal": args.time_limits_terminal}

    header = ["iteration", "seconds", *learner.metrics, "eval_return_mean", "eval_return_std", "normalized_score",
              "iterations_per_second"]
    start_iteration, seconds_before, rows = 0, 0.0, [header]
    if checkpoint is not None:
        learner.load_state_dict(checkpoint["learner"])
        buffer.generator.set_state(checkpoint["sampler_rng"])
        torch.set_rng_state(checkpoint["torch_rng"])
        start_iteration, seconds_before = checkpoint["iteration"], checkpoint["seconds"]
        rows = log_rows_up_to(metrics_path, header, start_iteration)  # rows past the checkpoint are written again
        print(f"resumed {run_dir} at iteration {start_iteration:,}")
    write_text_atomic(os.path.join(run_dir, "args.md"), "| argument | value |\n|---|---|\n" +
                      "".join(f"| {k} | {v} |\n" for k, v in asdict(args).items()))
    write_text_atomic(os.path.join(run_dir, "dataset.json"), json.dumps(dataset_card, indent=1))
    start_run_record(os.path.join(run_dir, "run.json"), args, in_effect, dataset_card, start_iteration,
                     dataset_built)
    wandb_run = start_wandb(args, run_dir) if args.track else None
    # TensorBoard (`tensorboard --logdir runs`): the rows of metrics.csv; a resumed run drops the events past its
    # checkpoint (purge_step), which it writes again
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(run_dir, purge_step=start_iteration + 1 if start_iteration else None)
    if not start_iteration:  # the arguments as a table, as CleanRL writes them
        table = "".join(f"|{k}|{v}|\n" for k, v in asdict(args).items())
        writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")

    start_time, window_start, window, totals = time.time() - seconds_before, time.time(), 0, {}
    checkpoint_iteration = start_iteration
    for iteration in range(start_iteration + 1, args.iterations + 1):
        metrics = learner.update(buffer.sample(args.batch_size))
        for k, v in metrics.items():
            totals[k] = totals.get(k, 0.0) + v  # stays on the device: no host sync per iteration
        window += 1
        evaluating = iteration % args.eval_every == 0 or iteration == args.iterations
        if iteration % args.log_every and not evaluating:
            continue
        means = {k: (v / window).item() for k, v in totals.items()}
        stop_if_diverged(means, learner.networks, iteration, checkpoint_path, checkpoint_iteration)
        speed = window / (time.time() - window_start)
        losses = "  ".join(f"{k} {v:.4g}" for k, v in means.items())
        print(f"iteration {iteration:>8,}  {losses}  {speed:.1f} it/s", flush=True)
        evaluation = ["", "", ""]
        if evaluating:
            frames = [] if args.capture_video and iteration == args.iterations else None
            mean, std = evaluate(learner.actor, args.task, episodes, args.seed, device, obs_convention, frames=frames)
            if frames:
                write_video(os.path.join(run_dir, "videos", f"iteration_{iteration}.mp4"), frames, args.task)
            evaluation = [mean, std, mean / buffer.return_mean]  # normalised score: return / dataset mean return
            print(f"iteration {iteration:>8,}  eval return {mean:.1f} +- {std:.1f}  normalised score "
                  f"{evaluation[2]:.3f}", flush=True)
        rows.append([iteration, round(time.time() - start_time, 1), *(means[k] for k in learner.metrics), *evaluation,
                     round(speed, 1)])
        write_rows_atomic(metrics_path, rows)
        scalars = {f"{'values' if name.startswith('q_') else 'losses'}/{name}": means[name] for name in learner.metrics}
        scalars["charts/SPS"] = speed
        if evaluating:
            scalars |= {"eval/return": evaluation[0], "eval/normalized_score": evaluation[2]}
        for tag, value in scalars.items():
            writer.add_scalar(tag, value, iteration)
        writer.flush()  # before the checkpoint: a resume never loses an event of a row it keeps
        if wandb_run is not None:
            wandb_run.log(scalars, step=iteration)
        if evaluating and args.save_model:
            save_model(os.path.join(run_dir, "model.pt"), learner.actor, args, N, obs_dim, act_dim, obs_convention,
                       buffer.return_mean, iteration)
        save_atomic({"script": SCRIPT, "args": asdict(args), "dataset": dataset_card,
                     "learner": learner.state_dict(), "sampler_rng": buffer.generator.get_state(),
                     "torch_rng": torch.get_rng_state(), "iteration": iteration,
                     "seconds": time.time() - start_time}, checkpoint_path)  # a stop loses at most --log-every
        checkpoint_iteration = iteration
        totals, window, window_start = {}, 0, time.time()
    writer.close()
    finish_run_record(run_dir, time.time() - start_time)
    if wandb_run is not None:
        wandb_run.finish()


def evaluate_saved_model(args: Args):
    """--eval-only: the actor of a model.pt on its task, once for each --messages value (what the agents hear)."""
    device = choose_device(args.device)
    actor, saved = load_model(args.eval_only, device)
    task = saved["args"]["task"]
    episodes = evaluation_episodes(args.eval_episodes, task)
    if args.attention_map and actor.comm is None:
        raise SystemExit(f"error: --attention-map: {args.eval_only} does not communicate (trained with --no-comm)")
    if args.attention_map and len(args.messages) > 1:
        raise SystemExit(f"error: --attention-map draws one evaluation: give one --messages value, not "
                         f"{len(args.messages)}")
    evaluations = {}
    for messages in args.messages:
        attention, frames = [] if args.attention_map else None, [] if args.capture_video else None
        try:  # an actor trained with --no-comm has no messages to replace
            mean, std = evaluate(actor, task, episodes, args.seed, device, saved["obs_convention"], messages,
                                 attention, frames)
        except ValueError as error:
            raise SystemExit(f"error: {error}") from None
        score = mean / saved["dataset_return_mean"]
        evaluations[messages] = {"return_mean": mean, "return_std": std, "normalized_score": score}
        print(f"{args.eval_only} ({task}, messages {messages}): return {mean:.1f} +- {std:.1f} over {episodes} "
              f"episodes, normalised score {score:.3f}")
        if frames:
            name = f"{os.path.splitext(os.path.basename(args.eval_only))[0]}_messages_{messages}.mp4"
            write_video(os.path.join(os.path.dirname(os.path.abspath(args.eval_only)), "videos", name), frames, task)
    if args.attention_map:
        weights = torch.cat(attention)  # (steps x episodes running, N, N)
        entropy = -(weights * weights.clamp_min(1e-12).log()).sum(-1).mean(0)  # per receiving agent, in nats
        draw_attention_map(args.attention_map, weights.mean(0).numpy(), entropy.numpy(), envs.agent_names(task),
                           f"{run_folder_name(args.eval_only)}: {episodes} episodes")
        print(f"wrote {args.attention_map}: mean attention weights (rows: who listens) and attention entropy")
    if args.eval_output:
        write_text_atomic(args.eval_output, json.dumps({"model": args.eval_only, "task": task, "episodes": episodes,
                                                        "seed": args.seed, "evaluations": evaluations}, indent=1))


# ---------------------------------------------------------------------------------------------------
# What follows does not teach CODA: argument checks, the run folder's lock and files, device choice, the
# divergence check and the benchmark. b3c_coda.py and omiga_coda.py hold the same copy (a test keeps it so).

SCRIPTS = ("b3c_coda.py", "omiga_coda.py")
# arguments a resumed run may change: they do not change what it computes
CHANGEABLE_ON_RESUME = ("iterations", "threads", "device", "resume", "run_name", "log_every", "save_model",
                        "eval_only", "messages", "eval_output", "attention_map", "capture_video", "benchmark", "track",
                        "wandb_project_name", "wandb_entity")


def common_argument_problems(args) -> list[str]:
    """The checks both algorithms share; an empty list when every argument is allowed."""
    problems = []
    for name in ("iterations", "batch_size", "learning_rate", "eval_every", "log_every", "hidden", "grad_clip"):
        if not getattr(args, name) > 0:
            problems.append(f"--{name.replace('_', '-')} {getattr(args, name)}: must be positive")
    if args.eval_episodes < 0:
        problems.append(f"--eval-episodes {args.eval_episodes}: must be positive (or 0 for the task's default)")
    if args.threads < 0:
        problems.append(f"--threads {args.threads}: must be positive (or 0 for torch's default)")
    if args.dataset_episodes is not None and args.dataset_episodes < 1:
        problems.append(f"--dataset-episodes {args.dataset_episodes}: must be at least 1 (or left out)")
    if not 0 <= args.gamma <= 1:
        problems.append(f"--gamma {args.gamma}: must lie in [0, 1]")
    if not 0 < args.tau <= 1:
        problems.append(f"--tau {args.tau}: must lie in (0, 1]")
    if args.comm and args.message_dim < 1:
        problems.append(f"--message-dim {args.message_dim}: must be at least 1 with communication (or use --no-comm)")
    if args.comm and (args.heads < 1 or args.message_dim % args.heads):
        problems.append(f"--heads {args.heads}: must be at least 1 and divide --message-dim {args.message_dim}")
    try:
        data.check(args.task, args.dataset)  # the task is known and every behaviour policy the dataset needs exists
    except ValueError as error:
        problems.append(str(error))
    return problems


def evaluation_episodes(requested: int, task: str) -> int:
    """--eval-episodes, where 0 means the task's default: 32 for MaMuJoCo, 100 for predator-prey."""
    return requested or (100 if task.startswith("pp-") else 32)


def hold_run_lock(run_dir: str):
    """One writer per run folder: an exclusive OS lock on runs/<run>/run.lock, held until the process ends (the
    OS releases it even on SIGKILL). A second process on the run exits at once, naming the holder's PID."""
    os.makedirs(run_dir, exist_ok=True)
    lock = open(os.path.join(run_dir, "run.lock"), "a+")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        raise SystemExit(f"{run_dir} is in use by process {lock.read().strip() or '(unknown)'}; wait for it to end "
                         f"or stop it, or choose another --run-name") from None
    lock.truncate(0)
    lock.write(f"{os.getpid()}\n")
    lock.flush()
    return lock


def load_file(path: str, what: str) -> dict:
    """A model.pt or checkpoint.pt as data: weights_only=True runs no code a crafted file holds. One line on
    any failure, naming the file."""
    if not os.path.isfile(path):
        raise SystemExit(f"{path}: no such file")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # damaged zip, truncated file, or a pickle that asks to run code
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        if reason.startswith("Weights only load failed"):
            reason = "it holds objects other than tensors and plain values; refused without loading them"
        raise SystemExit(f"{path}: not a readable {what} ({reason})") from None
    if not isinstance(saved, dict) or saved.get("script") not in SCRIPTS:
        raise SystemExit(f"{path}: not a {what} written by {' or '.join(SCRIPTS)}")
    if saved["script"] != SCRIPT:
        raise SystemExit(f"{path} was trained by {saved['script']}: use it with {saved['script']}")
    return saved


def open_checkpoint(path: str, args) -> dict | None:
    """With --resume, the checkpoint of the same run (every argument that changes the result as stored, and
    --iterations no lower than the checkpoint's); without, None, refusing to overwrite an earlier run."""
    if not args.resume:
        if os.path.exists(path):
            raise SystemExit(f"{os.path.dirname(path)} already holds a run ({path}): continue it with --resume, or "
                             f"choose another --run-name")
        return None
    if not os.path.exists(path):
        raise SystemExit(f"--resume: no checkpoint at {path}; run once without --resume first")
    checkpoint = load_file(path, "checkpoint.pt")
    given = asdict(args)
    differences = [f"--{k.replace('_', '-')} {given[k]} (the run has {v})" for k, v in checkpoint["args"].items()
                   if k not in CHANGEABLE_ON_RESUME and given.get(k) != v]
    if args.iterations < checkpoint["iteration"]:
        differences.append(f"--iterations {args.iterations} (the checkpoint is at {checkpoint['iteration']})")
    if differences:
        raise SystemExit(f"--resume {path}: not the same run: " + "; ".join(differences))
    return checkpoint


def machine_and_code() -> dict:
    """What produced a run's numbers: package versions, the code's commit, the CPU and its vector extensions
    (a dataset rolled out on another CPU's kernels can differ)."""
    import gymnasium
    import mujoco

    root = os.path.dirname(os.path.abspath(__file__))
    git = lambda *command: subprocess.run(["git", "-C", root, *command], capture_output=True, text=True,  # noqa: E731
                                          timeout=30).stdout.strip()
    try:
        commit, changed = git("rev-parse", "HEAD") or None, git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):  # no git, or not a clone
        commit, changed = None, ""
    cpu, flags = platform.machine(), []
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            lines = f.read().splitlines()
        cpu = next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), cpu)
        flags = next((line.split(":", 1)[1].split() for line in lines if line.startswith(("flags", "Features"))), [])
    vector = sorted(f for f in set(flags) if f.startswith(("sse", "ssse", "avx", "fma", "f16c", "amx", "asimd", "sve")))
    return {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "mujoco": mujoco.__version__, "gymnasium": gymnasium.__version__, "commit": commit,
            "uncommitted_changes": bool(changed), "cpu": cpu, "vector_extensions": vector,
            "threads": torch.get_num_threads()}


def other_dataset(run_dir: str, trained_on: dict, here: dict) -> str:
    """Why a run cannot resume on this machine's dataset: each statistic that differs, the CPU the run trained
    on and this one, and the two ways on."""
    differences = "; ".join(f"{key} {here.get(key)} (the run's {trained_on.get(key)})" for key in trained_on | here
                            if trained_on.get(key) != here.get(key))
    cpus = ""
    if os.path.exists(os.path.join(run_dir, "run.json")):
        with open(os.path.join(run_dir, "run.json")) as f:
            cpus = f" It trained on {json.load(f)['starts'][-1]['cpu']}; this machine is {machine_and_code()['cpu']}."
    return (f"this machine's rollout of {here['task']} {here['dataset']} differs from the one the run trained on: "
            f"{differences}.{cpus} Another CPU's kernels (an Intel Xeon's against an AMD EPYC's) roll out other "
            f"samples of the same policies: resume the run on a CPU like the one it started on, or delete "
            f"{run_dir} (and a parked copy, results/<run>/in_progress/) to train it again on this dataset")


def start_run_record(path: str, args, in_effect: dict, dataset_card: dict, start_iteration: int,
                     dataset_built: bool):
    """run.json: every argument, what was in effect, the dataset, and for every start (the first and each
    resume) the machine and the code; "finished" once the last evaluation is written."""
    record = {"script": SCRIPT, "args": asdict(args), "in_effect": in_effect, "dataset": dataset_card, "starts": [],
              "finished": False}
    if start_iteration and os.path.exists(path):
        with open(path) as f:
            record["starts"] = json.load(f)["starts"]
    record["starts"].append({"iteration": start_iteration, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                             "dataset_built": dataset_built, **machine_and_code()})
    write_text_atomic(path, json.dumps(record, indent=1))


def finish_run_record(run_dir: str, seconds: float):
    """Mark run.json finished, with the final evaluation of metrics.csv."""
    with open(os.path.join(run_dir, "run.json")) as f:
        record = json.load(f)
    with open(os.path.join(run_dir, "metrics.csv"), newline="") as f:
        final = [row for row in csv.DictReader(f) if row["eval_return_mean"]][-1]
    record |= {"finished": True, "iterations": int(final["iteration"]), "seconds": round(seconds, 1),
               "final_evaluation": {k: float(final[k]) for k in ("eval_return_mean", "eval_return_std",
                                                                   "normalized_score")}}
    write_text_atomic(os.path.join(run_dir, "run.json"), json.dumps(record, indent=1))


def write_text_atomic(path: str, text: str):
    """Write to a temporary file of this process, then rename it: a reader never sees half a file."""
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "w", newline="") as f:
        f.write(text)
    os.replace(tmp, path)


def write_rows_atomic(path: str, rows: list[list]):
    buffer = io.StringIO()
    csv.writer(buffer).writerows(rows)
    write_text_atomic(path, buffer.getvalue())


def save_atomic(obj, path):
    tmp = f"{path}.tmp.{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def log_rows_up_to(path: str, header: list[str], last: int) -> list[list]:
    """On resume, the rows of metrics.csv up to the checkpoint's iteration (those after it are written again)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or rows[0] != header:
        raise SystemExit(f"--resume: {path} does not start with the header {','.join(header)}")
    return rows[:1] + [row for row in rows[1:] if int(row[0]) <= last]


def save_model(path, actor, args, n_agents, obs_dim, act_dim, obs_convention, dataset_return_mean, iteration):
    """The actor and what evaluating it needs: its sizes, the observation convention, the normaliser of scores."""
    save_atomic({"script": SCRIPT, "actor": actor.state_dict(), "args": asdict(args), "n_agents": n_agents,
                 "obs_dim": obs_dim, "act_dim": act_dim, "obs_convention": obs_convention,
                 "dataset_return_mean": dataset_return_mean, "iteration": iteration}, path)


def load_model(path: str, device: torch.device):
    """The actor of a model.pt and what evaluating it needs."""
    saved = load_file(path, "model.pt")
    a = Args(**saved["args"])
    actor = Actor(saved["n_agents"], saved["obs_dim"], saved["act_dim"], a.hidden, a.comm, a.message_dim, a.heads)
    actor.load_state_dict(saved["actor"])
    return actor.to(device).eval(), saved


def run_folder_name(model_path: str) -> str:
    """The run a model file belongs to: its folder, or the folder above a parked run's in_progress/."""
    folder = os.path.dirname(os.path.abspath(model_path))
    return os.path.basename(os.path.dirname(folder) if os.path.basename(folder) == "in_progress" else folder)


def write_video(path: str, frames: list, task: str):
    """An mp4 of RGB frames at the task's frame rate (imageio with its ffmpeg plugin)."""
    import imageio.v2 as imageio

    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}.mp4"
    imageio.mimwrite(tmp, frames, fps=envs.make(task, 1).fps, macro_block_size=1)
    os.replace(tmp, path)
    print(f"wrote {path} ({len(frames)} frames)")


def draw_attention_map(path: str, weights: np.ndarray, entropy: np.ndarray, names: list[str], title: str):
    """An N x N heatmap of the mean attention weights (row i: how agent i spreads its attention over the senders)
    beside each agent's attention entropy, against log N for attention spread evenly."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    N = len(names)
    fig, (left, right) = plt.subplots(1, 2, figsize=(4 + 0.7 * N, 1.5 + 0.55 * N), width_ratios=(N, 2.5))
    image = left.imshow(weights, vmin=0, vmax=1, cmap="viridis")
    for i in range(N):
        for j in range(N):
            left.text(j, i, f"{weights[i, j]:.2f}", ha="center", va="center", fontsize=8,
                      color="black" if weights[i, j] > 0.6 else "white")
    left.set_xticks(range(N), names, rotation=45, ha="right", fontsize=8)
    left.set_yticks(range(N), names, fontsize=8)
    left.set_xlabel("sender (message attended to)")
    left.set_ylabel("receiver")
    fig.colorbar(image, ax=left, fraction=0.046)
    right.barh(range(N), entropy)
    right.axvline(math.log(N), color="k", ls=":", lw=1)
    right.set_yticks(range(N), names, fontsize=8)
    right.invert_yaxis()
    right.set_xlabel("entropy (nats); dotted: log N")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def start_wandb(args, run_dir: str):
    """--track: a W&B run named as the run folder, with every argument as its config; its id is kept in
    runs/<run>/wandb_id, so that --resume continues the same W&B run (which keeps the rows it already has)."""
    import wandb

    id_path = os.path.join(run_dir, "wandb_id")
    if os.path.exists(id_path):
        with open(id_path) as f:
            run_id = f.read().strip()
    else:
        run_id = uuid.uuid4().hex[:12]
        write_text_atomic(id_path, run_id + "\n")
    return wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, name=os.path.basename(run_dir),
                      id=run_id, resume="allow", config=asdict(args), dir=run_dir, save_code=True)


def choose_device(name: str) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available; use --device cpu")
    return torch.device(name)


def stop_if_diverged(means: dict, networks, iteration: int, checkpoint_path: str, checkpoint_iteration: int):
    """Stop the run with one message when a logged loss or a weight is NaN or inf, before anything is saved."""
    bad = [name for name, value in means.items() if not math.isfinite(value)]
    if not bad and all(torch.isfinite(p).all() for network in networks for p in network.parameters()):
        return
    last = (f"the last good checkpoint is {checkpoint_path} (iteration {checkpoint_iteration})" if checkpoint_iteration
            else "no checkpoint was written")
    raise SystemExit(f"training diverged at iteration {iteration}: {', '.join(bad) or 'the weights'} not finite; "
                     f"{last}. Try a smaller --learning-rate.")


def benchmark(args, iterations=300):
    """The update alone (sampling + one training iteration) at the task's sizes, on random data."""
    device = choose_device(args.device)
    torch.manual_seed(args.seed)
    env = envs.make(args.task, 1)
    dataset = data.random_dataset(args.task, episodes=100, episode_length=1000, seed=args.seed)
    buffer = data.ReplayBuffer(dataset, device)
    learner, _ = make_learner(args, env.n_agents, env.obs_dim, env.act_dim, env.state_dim, device, buffer)
    for _ in range(30):  # warm-up
        learner.update(buffer.sample(args.batch_size))
    if learner.device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(iterations):
        metrics = learner.update(buffer.sample(args.batch_size))
    next(iter(metrics.values())).item()  # waits for the device
    seconds = time.perf_counter() - start
    print(f"benchmark {args.task} comm={args.comm} device={learner.device} "
          f"threads={torch.get_num_threads()}: {iterations / seconds:.1f} iterations/s")


if __name__ == "__main__":
    args = tyro.cli(Args)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.eval_only:  # the task and network come from the saved model
        evaluate_saved_model(args)
        raise SystemExit
    problems = argument_problems(args)
    if problems:  # before any work: no dataset is built for a run that cannot start
        raise SystemExit("\n".join(f"error: {problem}" for problem in problems))
    benchmark(args) if args.benchmark else train(args)
