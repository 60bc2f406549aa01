"""OMIGA with CODA's attentional communication, one file (MIT licence). Docs: docs/omiga_coda.md.
Papers: CODA, "Learning Communication in Offline Multi-Agent Reinforcement Learning" (section 3.2); OMIGA, Wang
et al., "Offline Multi-Agent Reinforcement Learning with Implicit Global-to-Local Value Regularization", NeurIPS
2023. Official code of OMIGA: https://github.com/ZhengYinan-AIR/OMIGA.

    python omiga_coda.py --task hop --dataset mr             # OMIGA+CODA
    python omiga_coda.py --task hop --dataset mr --no-comm   # OMIGA, everything else identical

OMIGA turns a global value regularisation into local ones: per-agent Q_i and V_i, mixed by one
state-conditioned mixer of positive weights and a bias, are learnt in-sample, and every agent's
policy is fitted by advantage-weighted regression. With communication, every agent encodes its
observation, sends a message d_k = 8 wide, and acts on its own encoding and the attention over all
agents' messages. No messages exist in the data: the communication is trained only through the
policy objective (Eq. 6). Q, V and the mixer never see messages.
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

SCRIPT, RUN_PREFIX = "omiga_coda.py", "omiga"  # this file, and the start of its run names

MessageAblation = Literal["own", "others-shuffled", "others-mean", "self-only", "output-shuffled", "output-mean"]


@dataclass
class Args:
    task: str = "hop"
    """task name of envs.py (hop, ant, hc, hc-k0, hc-k1, sw-k0, pp-0.5, ...)"""
    dataset: str = "mr"
    """quality (e, m, mr, m1, m2), mixture (me, e-m1, e-m2, m1-m2, e-m), a .npz / .hdf5 file or a <name>.vlt/<uid>"""
    comm: bool = True
    """learn communication (CODA); --no-comm trains plain OMIGA"""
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
    """folder under runs/ (default omiga_coda__<task>__<dataset>__<seed>, omiga__... with --no-comm)"""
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
    alpha: float = 10.0
    """regularisation temperature of Eq. 1 / 6 (official OMIGA: 10)"""
    iterations: int = 1_000_000
    """training iterations (one policy, Q and V update each)"""
    batch_size: int = 128
    """transitions per iteration"""
    learning_rate: float = 5e-4
    """Adam learning rate of the policy, Q (with the mixer) and V"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """soft update rate of the target Q, V and mixer"""
    grad_clip: float = 1.0
    """gradient norm clip"""
    action_eps: float = 1e-3
    """data actions are clamped to +-(1 - action_eps) before atanh (official OMIGA: 1e-7; why not here: the
    Deviations of docs/omiga_coda.md)"""
    hidden: int = 256
    """width of the policy, Q and V layers"""
    mixer_hidden: int = 64
    """width of the mixer's hidden layer"""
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
        return mean.clamp(-9, 9), log_std.clamp(-5, 2)  # official OMIGA: mean in [-9, 9], log-std in [-5, 2]

    def log_prob(self, obs, action, action_eps):
        """log pi(a | o, m) of data actions, summed over action dimensions: (B, N). An action on the +-1 bound
        is scored as +-(1 - action_eps): its pre-tanh value is atanh(1 - action_eps) (1e-3: 3.8, 1e-7: 8.3)."""
        mean, log_std = self(obs)
        action = action.clamp(-1 + action_eps, 1 - action_eps)
        gaussian = -0.5 * ((torch.atanh(action) - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        return (gaussian - torch.log(1 - action ** 2)).sum(-1)  # minus the log of the tanh Jacobian

    def act(self, obs):
        """Deterministic action tanh(mean) (evaluation)."""
        return torch.tanh(self(obs)[0])


class AgentValues(nn.Module):
    """Shared per-agent Q_i(o^i, a^i, id) and V_i(o^i, id), 256-256 ReLU each."""

    def __init__(self, n_agents, obs_dim, act_dim, hidden):
        super().__init__()
        self.register_buffer("agent_ids", torch.eye(n_agents))
        self.q = nn.Sequential(nn.Linear(obs_dim + act_dim + n_agents, hidden), nn.ReLU(),
                               nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.v = nn.Sequential(nn.Linear(obs_dim + n_agents, hidden), nn.ReLU(),
                               nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def agent_q(self, obs, action):  # (B, N, obs_dim), (B, N, act_dim) -> (B, N)
        return self.q(torch.cat([obs, action, self.agent_ids.expand(obs.shape[0], -1, -1)], -1)).squeeze(-1)

    def agent_v(self, obs):  # (B, N, obs_dim) -> (B, N)
        return self.v(torch.cat([obs, self.agent_ids.expand(obs.shape[0], -1, -1)], -1)).squeeze(-1)


class Mixer(nn.Module):
    """One state-conditioned mixer for both decompositions: Q_tot = sum_i w_i Q_i + b, V_tot = sum_i w_i V_i + b,
    with w_i = |.| > 0."""

    def __init__(self, n_agents, state_dim, hidden):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(state_dim, hidden), nn.ReLU())
        self.weights = nn.Linear(hidden, n_agents)
        self.bias = nn.Linear(hidden, 1)

    def forward(self, state):  # (B, S) -> w (B, N) positive, b (B,)
        h = self.body(state)
        return self.weights(h).abs(), self.bias(h).squeeze(-1)


def q_objective(q_tot, reward, done, next_v_tot, gamma):
    """OMIGA's Q loss: the TD error of Q_tot = sum_i w_i Q_i + b against r + gamma (1 - d) V'_tot(s'), where
    V'_tot = sum_i w'_i V'_i(o'_i) + b' comes from the target networks: in-sample, no action is drawn for s'."""
    return F.mse_loss(q_tot, reward + gamma * (1 - done) * next_v_tot)


def weighted_advantage(target_q, v, w_target, alpha):
    """z_i = w'_i (Q'_i(o^i, a^i) - V_i(o^i)) / alpha, clamped to [-10, 10] as the official code does: (B, N)."""
    return ((w_target * target_q - w_target * v) / alpha).clamp(-10, 10)


def v_objective(z, v, w_target, alpha):
    """OMIGA's V loss, Eq. 1's value regularisation made local: mean_i [exp(z_i) + w'_i V_i / alpha]. Its minimum
    over V_i sets E_a[exp(z_i)] = 1, V_i = (alpha / w'_i) log E_a exp(w'_i Q'_i / alpha), a soft maximum of the
    data's Q'_i. The official code scales it by exp(-max_z), max_z = max(max z, -1): so is it here (the exp
    cannot overflow; the gradient is scaled by the same positive constant)."""
    max_z = torch.clamp(z.max(), min=-1.0).detach()
    return (torch.exp(z - max_z) + torch.exp(-max_z) * w_target * v / alpha).mean()


def policy_objective(z, log_prob):
    """Eq. 2 (Eq. 6 with the messages inside log_prob): advantage-weighted regression,
    -mean_i exp(z_i) log pi^i(a^i | o^i, m), the weights exp(z_i) held constant."""
    return -(torch.exp(z).detach() * log_prob).mean()


def soft_update(target: nn.Module, source: nn.Module, tau: float):
    """Polyak averaging of the target network towards its source, t <- t + tau (s - t)."""
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters()):
            t.lerp_(s, tau)


class OMIGA:
    """The networks, optimisers and one training iteration of OMIGA(+CODA)."""

    metrics = ("policy_loss", "q_loss", "v_loss")

    def __init__(self, args: Args, n_agents, obs_dim, act_dim, state_dim, device):
        self.args, self.device = args, device
        self.actor = Actor(n_agents, obs_dim, act_dim, args.hidden, args.comm, args.message_dim, args.heads).to(device)
        self.values = AgentValues(n_agents, obs_dim, act_dim, args.hidden).to(device)
        self.mixer = Mixer(n_agents, state_dim, args.mixer_hidden).to(device)
        self.target_values = AgentValues(n_agents, obs_dim, act_dim, args.hidden).to(device)
        self.target_mixer = Mixer(n_agents, state_dim, args.mixer_hidden).to(device)
        self.target_values.load_state_dict(self.values.state_dict())
        self.target_mixer.load_state_dict(self.mixer.state_dict())
        self.target_values.requires_grad_(False)
        self.target_mixer.requires_grad_(False)
        self.q_parameters = [*self.values.q.parameters(), *self.mixer.parameters()]  # the Q loss trains both
        # fused=True: one kernel for all parameters, the same arithmetic as Adam's loop over them
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.learning_rate, fused=True)
        self.q_optimizer = torch.optim.Adam(self.q_parameters, lr=args.learning_rate, fused=True)
        self.v_optimizer = torch.optim.Adam(self.values.v.parameters(), lr=args.learning_rate, fused=True)
        self.networks = (self.actor, self.values, self.mixer)  # what the divergence check inspects

    def update(self, batch):
        """One iteration in the official order: the policy step (Eq. 6), the Q step, the V step, the soft update
        of the target networks. No loss depends on another's step. Returns the metrics, detached."""
        args = self.args
        with torch.no_grad():  # the target networks
            w_target, _ = self.target_mixer(batch["state"])  # w'(s), (B, N)
            target_q = self.target_values.agent_q(batch["obs"], batch["action"])  # Q'_i(o^i, a^i), (B, N)
            next_w, next_b = self.target_mixer(batch["next_state"])
            next_v_tot = (next_w * self.target_values.agent_v(batch["next_obs"])).sum(-1) + next_b  # V'_tot(s')
        v = self.values.agent_v(batch["obs"])  # V_i(o^i), (B, N)
        z = weighted_advantage(target_q, v, w_target, args.alpha)

        log_prob = self.actor.log_prob(batch["obs"], batch["action"], args.action_eps)  # the messages inside
        policy_loss = policy_objective(z, log_prob)
        self.actor_optimizer.zero_grad()
        policy_loss.backward()  # into every agent's message encoder through every agent's log-likelihood
        nn.utils.clip_grad_norm_(self.actor.parameters(), args.grad_clip)
        self.actor_optimizer.step()

        w, b = self.mixer(batch["state"])
        q_tot = (w * self.values.agent_q(batch["obs"], batch["action"])).sum(-1) + b  # sum_i w_i Q_i + b
        q_loss = q_objective(q_tot, batch["reward"], batch["done"], next_v_tot, args.gamma)
        self.q_optimizer.zero_grad()
        q_loss.backward()
        nn.utils.clip_grad_norm_(self.q_parameters, args.grad_clip)
        self.q_optimizer.step()

        v_loss = v_objective(z, v, w_target, args.alpha)
        self.v_optimizer.zero_grad()
        v_loss.backward()
        nn.utils.clip_grad_norm_(self.values.v.parameters(), args.grad_clip)
        self.v_optimizer.step()

        soft_update(self.target_values, self.values, args.tau)
        soft_update(self.target_mixer, self.mixer, args.tau)
        return {"policy_loss": policy_loss.detach(), "q_loss": q_loss.detach(), "v_loss": v_loss.detach()}

    def state_dict(self):
        return {name: getattr(self, name).state_dict() for name in
                ("actor", "values", "mixer", "target_values", "target_mixer", "actor_optimizer", "q_optimizer",
                 "v_optimizer")}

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
    if not args.alpha > 0:
        problems.append(f"--alpha {args.alpha}: must be positive (it divides the advantage in Eq. 2)")
    if not 1e-7 <= args.action_eps < 1:  # below 1e-7, 1 - action_eps rounds to 1 in float32 and atanh is infinite
        problems.append(f"--action-eps {args.action_eps}: must lie in (0, 1) and be at least 1e-7 (float32 rounds "
                        f"1 - action_eps to 1 below that), e.g. 1e-3 (default) or 1e-7 (official)")
    if args.mixer_hidden < 1:
        problems.append(f"--mixer-hidden {args.mixer_hidden}: must be at least 1")
    return problems


def make_learner(args: Args, n_agents, obs_dim, act_dim, state_dim, device, buffer: data.ReplayBuffer):
    """OMIGA(+CODA); also returns what was in effect."""
    print(f"alpha {args.alpha}, action_eps {args.action_eps}")
    learner = OMIGA(args, n_agents, obs_dim, act_dim, state_dim, device)
    return learner, {"alpha": args.alpha, "action_eps": args.action_eps}


OFFICIAL_MIXER_INPUT = "every agent's z-scored concat(state, one_hot(i)), side by side"


def official_mixer_input(obs: np.ndarray) -> np.ndarray:
    """What official OMIGA's mixer sees in its observation convention: every agent's z-scored
    concat(state, one_hot(i)) side by side, (R, N (S + N)), in place of the raw state."""
    return obs.reshape(len(obs), -1)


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
