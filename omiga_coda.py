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

The run's record (runs/<run>/: metrics, checkpoints, TensorBoard, W&B) is record.py's; what the trained messages
carry (ablations, attention maps, probes) is messages.py's.
"""

import math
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

    # the run
    task: str = "hop"
    """task name of envs.py (hop, ant, hc, hc-k0, hc-k1, sw-k0, pp-0.5, ...)"""
    dataset: str = "mr"
    """quality (e, m, mr, m1, m2), mixture (me, e-m1, e-m2, m1-m2, e-m), a .npz / .hdf5 file or a <name>.vlt/<uid>"""
    comm: bool = True
    """learn communication (CODA); --no-comm trains plain OMIGA"""
    self_only: bool = False
    """the control of CODA: the same actor, but each agent's attention reads only its own message (Eq. 5 masked to
    the diagonal), so nothing of the other agents reaches it; runs are named omiga_coda_self__..."""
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
    """folder under runs/ (default omiga_coda__<task>__<dataset>__<seed>; omiga__... with --no-comm,
    omiga_coda_self__... with --self-only)"""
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
    with w_i = |.| >= 0."""

    def __init__(self, n_agents, state_dim, hidden):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(state_dim, hidden), nn.ReLU())
        self.weights = nn.Linear(hidden, n_agents)
        self.bias = nn.Linear(hidden, 1)

    def forward(self, state):  # (B, S) -> w (B, N) non-negative, b (B,)
        h = self.body(state)
        return self.weights(h).abs(), self.bias(h).squeeze(-1)


def q_objective(q_tot, reward, done, next_v_tot, gamma):
    """OMIGA's Q loss: the TD error of Q_tot = sum_i w_i Q_i + b against r + gamma (1 - d) V'_tot(s'), where
    V'_tot = sum_i w'_i V'_i(o'_i) + b' comes from the target networks: in-sample, no action is drawn for s'."""
    return F.mse_loss(q_tot, reward + gamma * (1 - done) * next_v_tot)


def weighted_advantage(target_q, v, w_target, alpha):
    """z_i = w'_i (Q'_i(o^i, a^i) - V_i(o^i)) / alpha, clamped to [-10, 10]: (B, N). paper.txt prints Eq. 2 / 6's
    weight as exp(w_i / alpha) (Q_i - V_i); this is the form of OMIGA's own paper and code, the exponent of the
    weight exp(w_i (Q_i - V_i) / alpha), which is what makes it an advantage weight. The paper says nothing of
    which networks enter z; as the official code: the target Q'_i and the target mixer's w'_i, the online V_i,
    and the clamp."""
    return ((w_target * target_q - w_target * v) / alpha).clamp(-10, 10)


def v_objective(z, v, w_target, alpha):
    """OMIGA's V loss, as OMIGA's paper (Wang et al. 2024) and official code give it (the CODA paper gives no V
    loss): the local form of Eq. 1's value regularisation: mean_i [exp(z_i) + w'_i V_i / alpha]. Its minimum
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
        self.args = args
        self.actor = Actor(n_agents, obs_dim, act_dim, args.hidden, args.comm, args.message_dim, args.heads,
                           args.self_only).to(device)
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
        of the target networks. No loss depends on another's step. Returns the metrics, detached.

        The batch (data.ReplayBuffer.sample): state and next_state (B, S), obs and next_obs (B, N, obs_dim), action
        (B, N, act_dim) in [-1, 1], reward (B,), done (B,): 1 where the next state is terminal, 0 at a time limit
        (the target bootstraps through it unless --time-limits-terminal)."""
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


def argument_problems(args: Args) -> list[str]:
    """The bad arguments of OMIGA, one line each naming it, its value and what is allowed (record.py checks
    the arguments both scripts share)."""
    problems = []
    if not args.alpha > 0:
        problems.append(f"--alpha {args.alpha}: must be positive (it divides the advantage in Eq. 2)")
    if not 1e-7 <= args.action_eps < 1:  # below 1e-7, 1 - action_eps rounds to 1 in float32 and atanh is infinite
        problems.append(f"--action-eps {args.action_eps}: must lie in (0, 1) and be at least 1e-7 (float32 rounds "
                        f"1 - action_eps to 1 below that), e.g. 1e-3 (default) or 1e-7 (official)")
    if args.mixer_hidden < 1:
        problems.append(f"--mixer-hidden {args.mixer_hidden}: must be at least 1")
    return problems


def make_learner(args: Args, n_agents, obs_dim, act_dim, state_dim, device, buffer: data.ReplayBuffer):
    """OMIGA(+CODA); also returns what was in effect. `buffer` is unused: OMIGA's settings do not depend on the
    data (B3C's critic clip does), and both scripts' make_learner take the same arguments (record.benchmark)."""
    print(f"alpha {args.alpha}, action_eps {args.action_eps}")
    learner = OMIGA(args, n_agents, obs_dim, act_dim, state_dim, device)
    return learner, {"alpha": args.alpha, "action_eps": args.action_eps}


OFFICIAL_MIXER_INPUT = "every agent's z-scored concat(state, one_hot(i)), side by side"


def official_mixer_input(obs: np.ndarray) -> np.ndarray:
    """What official OMIGA's mixer sees in its observation convention: every agent's z-scored
    concat(state, one_hot(i)) side by side, (R, N (S + N)), in place of the raw state."""
    return obs.reshape(len(obs), -1)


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
