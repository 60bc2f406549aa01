"""MAPPO for the behaviour policies of the offline datasets (CleanRL-style, one file).

Decentralised agents: every agent's Gaussian policy sees only its own local observation and a one-hot
agent id (one network shared by all agents); a centralised value function sees the global state. The
agents never communicate, like the online algorithms that made the paper's datasets.

    python mappo.py --task hc-k1 --total-steps 20000000
    python mappo.py --task hc-k1 --total-steps 30000000 --resume    # continue a stopped or finished run

Every evaluation writes a policy snapshot (runs/<run>/policies/step_<N>.pt: actor, observation
normaliser, evaluated return) and an atomic training checkpoint (runs/<run>/checkpoint.pt) that
--resume continues from. The environments restart fresh episodes on resume.
Why PPO: the environment steps dominate on a CPU (docs/envs.md measures them), and on-policy updates over
many parallel environments need one batched network call per step for all of them.
"""

import csv
import os
import time
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn as nn
import tyro

import envs


@dataclass
class Args:
    task: str = "hc-k1"
    """task name of envs.py (hop, ant, hc, hc-k0, hc-k1, sw-k0, pp-0.5, ...)"""
    seed: int = 0
    """seed of the environments, the network initialisation and the action noise"""
    total_steps: int = 20_000_000
    """environment steps (of all parallel environments together) to train for"""
    run_name: str = ""
    """folder under runs/ (default mappo__<task>__<seed>)"""
    resume: bool = False
    """continue from runs/<run>/checkpoint.pt"""
    threads: int = 1
    """torch CPU threads (1 lets two runs share a 2-core machine)"""
    evaluate: str = ""
    """path of a policy snapshot (runs/<run>/policies/step_<N>.pt or policies/<task>/<quality>.pt): print its
    deterministic return over --eval-episodes episodes (evaluation seed 123, as in docs/behaviour_policies.md)
    and exit"""

    # Algorithm specific arguments
    num_envs: int = 16
    """parallel environments"""
    num_steps: int = 256
    """steps per environment per rollout"""
    hidden: int = 64
    """width of the two hidden layers of the actor and the critic"""
    learning_rate: float = 3e-4
    """Adam learning rate, annealed linearly to zero over total_steps"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """lambda of generalised advantage estimation"""
    num_minibatches: int = 4
    """minibatches per epoch"""
    update_epochs: int = 10
    """epochs over each rollout"""
    clip_coef: float = 0.2
    """PPO ratio clip"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    ent_coef: float = 0.0
    """entropy bonus coefficient"""
    max_grad_norm: float = 0.5
    """gradient norm clip"""
    eval_every: int = 500_000
    """environment steps between evaluations (each writes a policy snapshot and a checkpoint)"""
    eval_episodes: int = 10
    """deterministic evaluation episodes, run in parallel"""


class RunningMeanStd(nn.Module):
    """Running mean and variance (parallel algorithm of Chan et al.), stored as buffers so they checkpoint."""

    def __init__(self, shape):
        super().__init__()
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    def update(self, x: torch.Tensor):  # x: (batch, *shape)
        x = x.double()
        batch_mean, batch_var, batch_count = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta, total = batch_mean - self.mean, self.count + batch_count
        self.mean += delta * batch_count / total
        self.var.copy_((self.var * self.count + batch_var * batch_count
                        + delta**2 * self.count * batch_count / total) / total)
        self.count.fill_(total)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / torch.sqrt(self.var + 1e-8)).clamp(-10, 10).float()


def mlp(in_dim, hidden, out_dim):
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                         nn.Linear(hidden, out_dim))


class Actor(nn.Module):
    """Shared decentralised Gaussian policy: agent i acts on (normalised o_i, one_hot(i)) only."""

    def __init__(self, n_agents, obs_dim, act_dim, hidden):
        super().__init__()
        self.obs_norm = RunningMeanStd((n_agents, obs_dim))  # one normaliser per agent
        self.register_buffer("agent_ids", torch.eye(n_agents))
        self.mean = mlp(obs_dim + n_agents, hidden, act_dim)
        self.log_std = nn.Parameter(torch.zeros(act_dim))
        # +-1 per agent and input / output: a policy trained with some joints' axes the other way round, converted
        # exactly to the environment's (the swimmer's, docs/behaviour_policies.md); all ones otherwise
        self.register_buffer("obs_sign", torch.ones(n_agents, obs_dim))
        self.register_buffer("action_sign", torch.ones(n_agents, act_dim))

    def forward(self, obs):  # obs (..., N, obs_dim) -> action mean and std, (..., N, act_dim)
        ids = self.agent_ids.expand(obs.shape[:-1] + (self.agent_ids.shape[0],))
        mean = self.mean(torch.cat([self.obs_norm.normalize(obs * self.obs_sign), ids], -1)) * self.action_sign
        return mean, self.log_std.exp().expand_as(mean)


class Critic(nn.Module):
    """Centralised value of the global state, trained on normalised returns."""

    def __init__(self, state_dim, hidden):
        super().__init__()
        self.state_norm = RunningMeanStd((state_dim,))
        self.value = mlp(state_dim, hidden, 1)

    def forward(self, state):  # (..., state_dim) -> (...)
        return self.value(self.state_norm.normalize(state)).squeeze(-1)


def evaluate(actor, task, episodes, seed):
    """Mean and std of the deterministic policy's return over `episodes` episodes run in parallel."""
    env = envs.make(task, episodes, seed=seed)
    obs, _ = env.reset()
    returns, done = np.zeros(episodes), np.zeros(episodes, bool)
    while not done.all():
        with torch.no_grad():
            mean, _ = actor(torch.from_numpy(obs))
        obs, _, reward, terminated, truncated, _ = env.step(mean.clamp(-1, 1).numpy())
        returns += reward * ~done
        done |= terminated | truncated
    env.close()
    return float(returns.mean()), float(returns.std())


def save_atomic(obj, path):
    tmp = f"{path}.tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def keep_log_rows_up_to(path, column, last):
    """On resume, drop the log rows written after the checkpoint, so that no step appears twice."""
    if os.path.exists(path):
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
        kept = rows[:1] + [row for row in rows[1:] if int(row[rows[0].index(column)]) <= last]
        with open(f"{path}.tmp", "w", newline="") as f:
            csv.writer(f).writerows(kept)
        os.replace(f"{path}.tmp", path)


def policy_snapshot(actor, args, step, eval_mean, eval_std):
    """What data.py needs to roll out a behaviour policy, and no more."""
    return {"task": args.task, "hidden": args.hidden, "actor": actor.state_dict(), "step": step,
            "eval_return_mean": eval_mean, "eval_return_std": eval_std, "args": asdict(args)}


def load_policy(path: str):
    """A behaviour policy snapshot (policy_snapshot), the one reader of these files: (actor, snapshot dict)."""
    try:
        snapshot = torch.load(path, map_location="cpu", weights_only=True)  # data: a crafted file runs no code
    except Exception as error:
        reason = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise ValueError(f"policy {path} is not a readable policy snapshot ({reason})") from None
    shapes = snapshot["actor"]
    n_agents, obs_dim = shapes["obs_norm.mean"].shape
    actor = Actor(n_agents, obs_dim, shapes["log_std"].shape[0], snapshot["hidden"])
    signs = {"obs_sign": actor.obs_sign, "action_sign": actor.action_sign}  # snapshots before them hold none
    actor.load_state_dict(signs | snapshot["actor"])
    return actor.eval(), snapshot


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.evaluate:
        actor, snapshot = load_policy(args.evaluate)
        mean, std = evaluate(actor, snapshot["task"], args.eval_episodes, seed=123)
        print(f"{args.evaluate} ({snapshot['task']}, step {snapshot['step']:,}): deterministic return "
              f"{mean:.1f} +- {std:.1f} over {args.eval_episodes} episodes")
        raise SystemExit
    run_dir = os.path.join("runs", args.run_name or f"mappo__{args.task}__{args.seed}")
    os.makedirs(os.path.join(run_dir, "policies"), exist_ok=True)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)

    env = envs.make(args.task, args.num_envs, seed=args.seed)
    N, obs_dim, act_dim, state_dim = env.n_agents, env.obs_dim, env.act_dim, env.state_dim
    actor = Actor(N, obs_dim, act_dim, args.hidden)
    critic = Critic(state_dim, args.hidden)
    return_norm = RunningMeanStd(())  # scale of the discounted return, for reward scaling
    parameters = [*actor.parameters(), *critic.parameters()]
    optimizer = torch.optim.Adam(parameters, lr=args.learning_rate, eps=1e-5)
    step, seconds_before = 0, 0.0

    checkpoint_path = os.path.join(run_dir, "checkpoint.pt")
    if args.resume:
        if not os.path.exists(checkpoint_path):
            raise FileNotFoundError(f"--resume: no checkpoint at {checkpoint_path}; run once without --resume first")
        checkpoint = torch.load(checkpoint_path, weights_only=True)
        actor.load_state_dict(checkpoint["actor"])
        critic.load_state_dict(checkpoint["critic"])
        return_norm.load_state_dict(checkpoint["return_norm"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        torch.set_rng_state(checkpoint["torch_rng"])
        step, seconds_before = checkpoint["step"], checkpoint.get("seconds", 0.0)
        env = envs.make(args.task, args.num_envs, seed=args.seed + step)  # fresh episodes, new noise
        keep_log_rows_up_to(os.path.join(run_dir, "progress.csv"), "step", step)
        print(f"resumed {run_dir} at step {step}")
    else:
        print("| argument | value |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in asdict(args).items()))

    log_path = os.path.join(run_dir, "progress.csv")
    log_fields = ["step", "seconds", "train_return", "eval_return_mean", "eval_return_std",
                  "policy_loss", "value_loss", "entropy", "action_std", "steps_per_second"]
    if not os.path.exists(log_path):
        with open(log_path, "w", newline="") as f:
            csv.writer(f).writerow(log_fields)

    T, E = args.num_steps, args.num_envs
    obs_buf = torch.zeros((T, E, N, obs_dim))
    state_buf = torch.zeros((T, E, state_dim))
    action_buf = torch.zeros((T, E, N, act_dim))
    logprob_buf = torch.zeros((T, E, N))
    reward_buf = torch.zeros((T, E))
    done_buf = torch.zeros((T, E))
    value_buf = torch.zeros((T, E))
    discounted_return = np.zeros(E)
    recent_returns = deque(maxlen=20)  # returns of the last finished training episodes

    start_time = time.time() - seconds_before
    obs, state = (torch.from_numpy(x) for x in env.reset())
    if step == 0:
        actor.obs_norm.update(obs)
        critic.state_norm.update(state)
    next_eval = (step // args.eval_every + 1) * args.eval_every
    while step < args.total_steps:
        rollout_start = time.time()
        for g in optimizer.param_groups:
            g["lr"] = args.learning_rate * max(1.0 - step / args.total_steps, 0.0)
        for t in range(T):
            with torch.no_grad():
                mean, std = actor(obs)
                dist = torch.distributions.Normal(mean, std)
                action = dist.sample()
                obs_buf[t], state_buf[t], action_buf[t] = obs, state, action
                logprob_buf[t] = dist.log_prob(action).sum(-1)
                value_buf[t] = critic(state)
            next_obs, next_state, reward, terminated, truncated, info = env.step(action.numpy())
            # reward scaling by the running std of the discounted return
            discounted_return = discounted_return * args.gamma + reward
            return_norm.update(torch.from_numpy(discounted_return))
            discounted_return[terminated | truncated] = 0.0
            scaled = torch.from_numpy(reward).double() / torch.sqrt(return_norm.var + 1e-8)
            # a time limit is not a terminal: bootstrap from the value of the final state
            cut = torch.from_numpy(truncated & ~terminated)
            if cut.any():
                with torch.no_grad():
                    scaled[cut] += args.gamma * critic(torch.from_numpy(info["final_state"][cut.numpy()])).double()
            reward_buf[t] = scaled.float()
            done_buf[t] = torch.from_numpy(terminated | truncated).float()
            recent_returns.extend(info["episode_return"][terminated | truncated])
            obs, state = torch.from_numpy(next_obs), torch.from_numpy(next_state)
        step += T * E

        # generalised advantage estimation, one team advantage shared by all agents
        with torch.no_grad():
            next_value = critic(state)
        advantages = torch.zeros((T, E))
        last = torch.zeros(E)
        for t in reversed(range(T)):
            following = next_value if t == T - 1 else value_buf[t + 1]
            nonterminal = 1.0 - done_buf[t]
            delta = reward_buf[t] + args.gamma * following * nonterminal - value_buf[t]
            last = delta + args.gamma * args.gae_lambda * nonterminal * last
            advantages[t] = last
        returns = advantages + value_buf

        b_obs, b_state = obs_buf.reshape(T * E, N, obs_dim), state_buf.reshape(T * E, state_dim)
        b_action, b_logprob = action_buf.reshape(T * E, N, act_dim), logprob_buf.reshape(T * E, N)
        b_adv, b_return = advantages.reshape(-1), returns.reshape(-1)
        minibatch = T * E // args.num_minibatches
        for _ in range(args.update_epochs):
            for idx in torch.randperm(T * E).split(minibatch):
                mean, std = actor(b_obs[idx])
                dist = torch.distributions.Normal(mean, std)
                ratio = (dist.log_prob(b_action[idx]).sum(-1) - b_logprob[idx]).exp()  # (B, N)
                adv = (b_adv[idx] - b_adv[idx].mean()) / (b_adv[idx].std() + 1e-8)
                adv = adv[:, None]  # every agent's ratio is weighted by the team advantage
                policy_loss = -torch.min(ratio * adv, ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef) * adv).mean()
                value_loss = 0.5 * ((critic(b_state[idx]) - b_return[idx]) ** 2).mean()
                entropy = dist.entropy().sum(-1).mean()
                loss = policy_loss + args.vf_coef * value_loss - args.ent_coef * entropy
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(parameters, args.max_grad_norm)
                optimizer.step()
        # the normalisers move between rollouts only, so the update sees the inputs the rollout saw
        actor.obs_norm.update(b_obs)
        critic.state_norm.update(b_state)
        steps_per_second = T * E / (time.time() - rollout_start)

        row = {"step": step, "seconds": round(time.time() - start_time, 1),
               "train_return": np.mean(recent_returns) if recent_returns else "",
               "eval_return_mean": "", "eval_return_std": "", "policy_loss": policy_loss.item(),
               "value_loss": value_loss.item(), "entropy": entropy.item(),
               "action_std": actor.log_std.exp().mean().item(), "steps_per_second": round(steps_per_second)}
        if step >= next_eval or step >= args.total_steps:
            next_eval += args.eval_every
            eval_mean, eval_std = evaluate(actor, args.task, args.eval_episodes, seed=10_000 + args.seed)
            row["eval_return_mean"], row["eval_return_std"] = eval_mean, eval_std
            save_atomic(policy_snapshot(actor, args, step, eval_mean, eval_std),
                        os.path.join(run_dir, "policies", f"step_{step:09d}.pt"))
            save_atomic({"actor": actor.state_dict(), "critic": critic.state_dict(),
                         "return_norm": return_norm.state_dict(), "optimizer": optimizer.state_dict(),
                         "torch_rng": torch.get_rng_state(), "step": step, "seconds": time.time() - start_time,
                         "args": asdict(args)}, checkpoint_path)
            print(f"step {step:>10,}  eval return {eval_mean:8.1f} +- {eval_std:6.1f}  "
                  f"train return {row['train_return'] if recent_returns else float('nan'):8.1f}  "
                  f"std {row['action_std']:.3f}  {steps_per_second:,.0f} steps/s", flush=True)
        with open(log_path, "a", newline="") as f:
            csv.writer(f).writerow([row[k] for k in log_fields])
    env.close()
