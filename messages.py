"""What a trained actor's messages carry: evaluate a saved actor of either algorithm (b3c_coda.py or omiga_coda.py,
read from the file) as trained or with what the agents hear replaced (the message ablation), and draw where
each agent's attention goes (Eq. 5's weights).

    python messages.py runs/b3c_coda__hc-k1__e-m2__0/model.pt                  # the return, messages as trained
    python messages.py results/b3c_coda__hc-k1__e-m2__0/actor.pt --messages own others-shuffled self-only
    python messages.py results/b3c_coda__hc-k1__e-m2__0/actor.pt --attention-map attention.png
    python messages.py runs/b3c__hc-k1__e-m2__0/model.pt --capture-video    # an mp4 of the first episode

The ablation keeps every agent's own message c^i and replaces only what the others send; the training scripts'
evaluate() runs the episodes, with the replacement hooked onto the actor's communication module.
"""

import importlib
import json
import math
import os
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import tyro

import data
import envs
import record

MessageAblation = Literal["own", "others-shuffled", "others-mean", "self-only", "output-shuffled", "output-mean"]


@dataclass
class Args:
    model: tyro.conf.Positional[str]
    """a model.pt of a training run (runs/<run>/model.pt) or a committed actor (results/<run>/actor.pt)"""
    messages: tuple[MessageAblation, ...] = ("own",)
    """what the agents hear, one evaluation for each value given. own: as trained; others-shuffled / others-mean /
    self-only: every agent keeps its own message and hears, from the other agents, what they send in another
    evaluation environment, their mean over the environments, or nothing; output-shuffled / output-mean: the
    whole output of the communication module (own message included) of another environment, or its mean"""
    eval_episodes: int = 0
    """evaluation episodes run in parallel (0: 32 for MaMuJoCo, 100 for predator-prey)"""
    seed: int = 0
    """seed of the evaluation environments (and of the shuffles)"""
    output: str = ""
    """also write the evaluations (for each --messages value: return mean and std, normalised score) to this JSON"""
    attention_map: str = ""
    """draw to this PNG the mean attention weight each agent puts on each agent's message over the evaluation
    (own messages), and each agent's attention entropy"""
    capture_video: bool = False
    """an mp4 of the first episode of each evaluation, under videos/ beside the model file"""
    device: str = "auto"
    """cpu, cuda, or auto (cuda when available)"""
    threads: int = 0
    """torch CPU threads (0: torch's default, one per core)"""


def load_actor(path: str, device: torch.device):
    """The training script that wrote a model file (its module), the actor in it, and what evaluating it needs."""
    saved = record.load_file(path, "model.pt")
    if "swimmer_axes" in saved:  # its observations and actions have the other sign on rot1-rot9 (docs/envs.md)
        raise SystemExit(f"{path} was trained on the swimmer with {saved['swimmer_axes']} (before envs.py took "
                         f"MaMuJoCo's axes): evaluate it with the code of commit 743fd8d")
    module = importlib.import_module(os.path.splitext(saved["script"])[0])
    trained = saved["args"]
    actor = module.Actor(saved["n_agents"], saved["obs_dim"], saved["act_dim"], trained["hidden"], trained["comm"],
                         trained["message_dim"], trained["heads"])
    actor.load_state_dict(saved["actor"])  # a float16 actor (committed before float32 ones) is cast to float32
    return module, actor.to(device).eval(), saved


def attend(comm, c: torch.Tensor, heard: torch.Tensor, self_only: bool = False):
    """Eq. 5 written out, with who hears what as an input: agent i's query c^i attends over the messages it hears,
    heard[:, i] (E, N receivers, N senders, d_k; its own on the diagonal), then the residual connection and layer
    norm. With heard[:, i, j] = c^j this is the communication module's output; self_only masks every sender but i.
    Returns that output (E, N, d_k) and the attention weights (E, N receivers, N senders), averaged over heads."""
    E, N, d_k = c.shape
    heads, width = comm.heads, d_k // comm.heads
    W_q, W_k, W_v = comm.query_key_value.weight.split(d_k)
    q = (c @ W_q.T).view(E, N, heads, width)
    k, v = ((heard @ W.T).view(E, N, N, heads, width) for W in (W_k, W_v))
    scores = torch.einsum("eihd,eijhd->eihj", q, k) / math.sqrt(width)  # (E, N, heads, N senders)
    if self_only:
        scores = scores.masked_fill(~torch.eye(N, dtype=torch.bool, device=c.device)[None, :, None], float("-inf"))
    weights = scores.softmax(-1)
    attended = torch.einsum("eihj,eijhd->eihd", weights, v).reshape(E, N, d_k)
    return comm.norm(c + attended), weights.mean(2)


def own_messages(comm, encoding: torch.Tensor):
    """c = f_c(e) and heard[:, i, j] = c^j: every agent hears every agent's own message, as in training."""
    c = comm.message(encoding)
    return c, c[:, None].expand(-1, c.shape[1], -1, -1)


def derangement(n: int, generator: torch.Generator, device) -> torch.Tensor:
    """A random permutation of range(n) that moves every element (n >= 2)."""
    identity = torch.arange(n, device=device)
    while True:
        order = torch.randperm(n, generator=generator, device=device)
        if not (order == identity).any():
            return order


def replace_received_messages(actor, messages: str, generator: torch.Generator):
    """A forward hook on the actor's communication module that changes what the agents receive: "others-shuffled"
    (the other agents' messages of another evaluation environment, a new derangement of the environments every
    step), "others-mean" (their mean over the environments), "self-only" (attention restricted to the agent itself:
    no one to listen to); "output-shuffled" and "output-mean" replace the module's whole output, own message
    included. Returns the hook's handle; None for "own"."""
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
        c, own = own_messages(module, inputs[0])
        if messages == "self-only":
            return attend(module, c, own, self_only=True)[0]
        others = c[derangement(E, generator, c.device)] if messages == "others-shuffled" else \
            c.mean(0, keepdim=True).expand_as(c)
        diagonal = torch.eye(c.shape[1], dtype=torch.bool, device=c.device)[None, :, :, None]
        return attend(module, c, torch.where(diagonal, own, others[:, None].expand_as(own)))[0]

    return actor.comm.register_forward_hook(replace)


def evaluate(module, actor, saved: dict, episodes: int, seed: int, device, messages: str = "own", frames=None):
    """The training script's evaluate() of the actor, with what the agents hear replaced as `messages` says."""
    hook = replace_received_messages(actor, messages, torch.Generator(device).manual_seed(seed))
    try:
        return module.evaluate(actor, saved["args"]["task"], episodes, seed, device, saved["obs_convention"], frames)
    finally:
        if hook is not None:
            hook.remove()


def attention_over_episodes(actor, task: str, episodes: int, seed: int, device, obs_convention: str) -> torch.Tensor:
    """Eq. 5's weights at every step of every evaluation episode while it runs: (steps x episodes, N, N), row i
    what agent i listens to. The episodes are those of evaluate()."""
    weights, running = [], []

    def record_weights(comm, inputs):  # the module's input is every agent's encoding e
        weights.append(attend(comm, *own_messages(comm, inputs[0]))[1].cpu())

    recorder = actor.comm.register_forward_pre_hook(record_weights)
    env = envs.make(task, episodes, seed=envs.evaluation_seed(seed))
    obs, state = env.reset()
    done = np.zeros(episodes, bool)
    while not done.all():
        if obs_convention != "raw":  # the published data's: omiga_obs of the state, as the official code
            obs = data.observation(state, env.n_agents, obs_convention)
        with torch.no_grad():
            action = actor.act(torch.as_tensor(obs, device=device)).cpu().numpy()
        running.append(torch.as_tensor(~done))
        obs, state, _, terminated, truncated, _ = env.step(action)
        done |= terminated | truncated
    env.close()
    recorder.remove()
    return torch.cat([w[r] for w, r in zip(weights, running)])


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


def run_folder_name(model_path: str) -> str:
    """The run a model file belongs to: its folder, or the folder above a parked run's in_progress/."""
    folder = os.path.dirname(os.path.abspath(model_path))
    return os.path.basename(os.path.dirname(folder) if os.path.basename(folder) == "in_progress" else folder)


def main(args: Args):
    device = record.choose_device(args.device)
    module, actor, saved = load_actor(args.model, device)
    task = saved["args"]["task"]
    episodes = record.evaluation_episodes(args.eval_episodes, task)
    if args.attention_map and actor.comm is None:
        raise SystemExit(f"error: --attention-map: {args.model} does not communicate (trained with --no-comm)")
    evaluations = {}
    for messages in args.messages:
        frames = [] if args.capture_video else None
        try:  # an actor trained with --no-comm has no messages to replace
            mean, std = evaluate(module, actor, saved, episodes, args.seed, device, messages, frames)
        except ValueError as error:
            raise SystemExit(f"error: {error}") from None
        score = mean / saved["dataset_return_mean"]
        evaluations[messages] = {"return_mean": mean, "return_std": std, "normalized_score": score}
        print(f"{args.model} ({task}, messages {messages}): return {mean:.1f} +- {std:.1f} over {episodes} "
              f"episodes, normalised score {score:.3f}")
        if frames:
            name = f"{os.path.splitext(os.path.basename(args.model))[0]}_messages_{messages}.mp4"
            record.write_video(os.path.join(os.path.dirname(os.path.abspath(args.model)), "videos", name), frames, task)
    if args.attention_map:
        weights = attention_over_episodes(actor, task, episodes, args.seed, device, saved["obs_convention"])
        entropy = -(weights * weights.clamp_min(1e-12).log()).sum(-1).mean(0)  # per receiving agent, in nats
        draw_attention_map(args.attention_map, weights.mean(0).numpy(), entropy.numpy(), envs.agent_names(task),
                           f"{run_folder_name(args.model)}: {episodes} episodes")
        print(f"wrote {args.attention_map}: mean attention weights (rows: who listens) and attention entropy")
    if args.output:
        record.write_text_atomic(args.output, json.dumps({"model": args.model, "task": task, "episodes": episodes,
                                                          "seed": args.seed, "evaluations": evaluations}, indent=1))


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    main(args)
