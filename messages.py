"""What a trained actor's messages carry: evaluate a saved actor of either algorithm (b3c_coda.py or omiga_coda.py,
read from the file) as trained or with what the agents hear replaced (the message ablation), and draw where
each agent's attention goes (Eq. 5's weights), and probe whether the messages carry what an agent cannot observe.

    python messages.py runs/b3c_coda__hc-k1__e-m2__0/model.pt                  # the return, messages as trained
    python messages.py results/b3c_coda__hc-k1__e-m2__0/actor.pt --messages own others-shuffled self-only
    python messages.py results/b3c_coda__hc-k1__e-m2__0/actor.pt --attention-map attention.png
    python messages.py runs/b3c__hc-k1__e-m2__0/model.pt --capture-video    # an mp4 of the first episode
    python messages.py results/b3c_coda__hc-k1__e-m2__0/actor.pt --probe probe.json   # what the messages carry

The ablation keeps every agent's own message c^i and replaces only what the others send; the training scripts'
evaluate() runs the episodes, with the replacement hooked onto the actor's communication module.
"""

import importlib.util
import json
import math
import os
import sys
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import tyro

import data
import envs
import record

ROOT = os.path.dirname(os.path.abspath(__file__))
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
    noise_floor: tuple[int, ...] = ()
    """also evaluate the actor's own messages on the evaluation environments of each of these seeds: how far its
    return moves with the episodes alone, the band an ablation's drop must clear"""
    output: str = ""
    """also write the evaluations (for each --messages value: return mean and std, normalised score) to this JSON"""
    attention_map: str = ""
    """draw to this PNG the mean attention weight each agent puts on each agent's message over the evaluation
    (own messages), and each agent's attention entropy"""
    capture_video: bool = False
    """an mp4 of the first episode of each evaluation, under videos/ beside the model file"""
    probe: str = ""
    """write to this JSON, per agent, how well ridge regression predicts the state entries the agent does not
    observe from its observation alone, with its policy layer's message input, with its own encoding e^i, and with
    both (held-out R^2, the last quarter of the evaluation episodes), with bootstrap intervals of what the message
    input adds, over those episodes"""
    script: str = ""
    """the training script that wrote the model file, when it is not in this project's folder (a copy of
    b3c_coda.py or omiga_coda.py kept elsewhere); by default the script the file names, from this folder"""
    device: str = "auto"
    """cpu, cuda, or auto (cuda when available)"""
    threads: int = 0
    """torch CPU threads (0: torch's default, one per core)"""


def training_script(path: str, name: str, given: str = ""):
    """The module of the training script `name` that wrote the model file at `path`: the .py file of that name in
    this project's folder, or `given` (--script) when it lies elsewhere. Nothing else is imported."""
    file = given or os.path.join(ROOT, name)
    if os.path.basename(file) != name:
        raise SystemExit(f"--script {given}: {path} was written by {name}, not by {os.path.basename(given)}")
    if not os.path.isfile(file):
        raise SystemExit(f"{path} was written by {name}, which is not in {ROOT}: give its file with --script")
    module_name = name.removesuffix(".py")
    loaded = sys.modules.get(module_name)
    if loaded is not None and os.path.abspath(getattr(loaded, "__file__", "")) == os.path.abspath(file):
        return loaded
    spec = importlib.util.spec_from_file_location(module_name, file)
    module = sys.modules[module_name] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_actor(path: str, device: torch.device, script: str = ""):
    """The training script that wrote a model file (its module; `script`: its file, when it is not in this project's
    folder), the actor in it, and what evaluating it needs."""
    saved = record.load_file(path, "model.pt")
    if "swimmer_axes" in saved:  # its observations and actions have the other sign on rot1-rot9 (docs/envs.md)
        raise SystemExit(f"{path} was trained on the swimmer with {saved['swimmer_axes']} (before envs.py took "
                         f"MaMuJoCo's axes): evaluate it with the code of commit 743fd8d")
    module = training_script(path, saved["script"], script)
    trained = saved["args"]
    actor = module.Actor(saved["n_agents"], saved["obs_dim"], saved["act_dim"], trained["hidden"], trained["comm"],
                         trained["message_dim"], trained["heads"], trained.get("self_only", False))
    actor.load_state_dict(saved["actor"])  # a float16 actor (committed before float32 ones) is cast to float32
    return module, actor.to(device).eval(), saved


def attend(comm, c: torch.Tensor, heard: torch.Tensor, self_only: bool = False):
    """Eq. 5 written out, with who hears what as an input: agent i's query c^i attends over the messages it hears,
    heard[:, i] (E, N receivers, N senders, d_k; its own on the diagonal), then the residual connection and layer
    norm. With heard[:, i, j] = c^j this is the communication module's output; self_only (or a control trained
    with --self-only) masks every sender but i.
    Returns that output (E, N, d_k) and the attention weights (E, N receivers, N senders), averaged over heads."""
    E, N, d_k = c.shape
    heads, width = comm.heads, d_k // comm.heads
    W_q, W_k, W_v = comm.query_key_value.weight.split(d_k)
    q = (c @ W_q.T).view(E, N, heads, width)
    k, v = ((heard @ W.T).view(E, N, N, heads, width) for W in (W_k, W_v))
    scores = torch.einsum("eihd,eijhd->eihj", q, k) / math.sqrt(width)  # (E, N, heads, N senders)
    if self_only or comm.self_only:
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
    """The training script's evaluate() of the actor, with what the agents hear replaced as `messages` says: the
    return's mean and std."""
    hook = replace_received_messages(actor, messages, torch.Generator(device).manual_seed(seed))
    try:
        return module.evaluate(actor, saved["args"]["task"], episodes, seed, device, saved["obs_convention"],
                               frames)[:2]
    finally:
        if hook is not None:
            hook.remove()


def record_episodes(actor, task: str, episodes: int, seed: int, device, obs_convention: str) -> dict:
    """Every step of evaluate()'s episodes, while each runs: what each agent observes ("obs", (R, N, obs_dim)) and
    the global state ("state", (R, S)), what its policy layer reads besides its own encoding ("message": the
    communication module's output, (R, N, d_k); for an actor without one, the policy layer's output, (R, N, hidden)),
    Eq. 5's weights of a communicating actor ("attention", (R, N, N)), and each row's episode ("episode", (R,))."""
    steps = {"obs": [], "state": [], "encoding": [], "message": [], "attention": [], "episode": []}

    def record_attention(comm, inputs):  # the module's input is every agent's encoding e
        steps["attention"].append(attend(comm, *own_messages(comm, inputs[0]))[1].cpu())

    def record_message(module, inputs, output):
        steps["message"].append(output.cpu())

    def record_encoding(module, inputs, output):
        steps["encoding"].append(output.cpu())

    hooks = [actor.comm.register_forward_pre_hook(record_attention), actor.comm.register_forward_hook(record_message)] \
        if actor.comm is not None else [actor.policy_layer.register_forward_hook(record_message)]
    hooks.append(actor.encoder.register_forward_hook(record_encoding))
    env = envs.make(task, episodes, seed=envs.evaluation_seed(seed))
    obs, state = env.reset()
    done, running = np.zeros(episodes, bool), []
    while not done.all():
        steps["obs"].append(torch.as_tensor(obs))  # what the agents observe, before any published transform
        steps["state"].append(torch.as_tensor(state))
        steps["episode"].append(torch.arange(episodes))
        if obs_convention != "raw":  # the published data's: omiga_obs of the state, as the official code
            obs = data.observation(state, env.n_agents, obs_convention)
        with torch.no_grad():
            action = actor.act(torch.as_tensor(obs, device=device)).cpu().numpy()
        running.append(torch.as_tensor(~done))
        obs, state, _, terminated, truncated, _ = env.step(action)
        done |= terminated | truncated
    env.close()
    for hook in hooks:
        hook.remove()
    return {name: torch.cat([x[r] for x, r in zip(values, running)]).numpy() for name, values in steps.items()
            if values}


def unobserved(task: str) -> list[np.ndarray] | None:
    """Per agent, the state indices its observation leaves out; None where every agent observes the whole state.
    MaMuJoCo: the joints beyond its K-hop view. Predator-prey, whose state is the three predators' observations
    side by side: the other two's (their positions and velocities, and what each sees of the prey within its view
    radius)."""
    env = envs.make(task, 1)
    if envs.parse_task(task)[0] == "pp":
        blocks = np.arange(env.state_dim).reshape(env.n_agents, env.obs_dim)
        return [np.delete(blocks, i, axis=0).ravel() for i in range(env.n_agents)]
    hidden = [np.setdiff1d(np.arange(env.state_dim), view) for view in env.obs_index]
    return None if all(len(h) == 0 for h in hidden) else hidden


PENALTIES = 10.0 ** np.arange(-3, 4)  # the ridge penalties cross-validation chooses from


def ridge_r2(train_x, train_y, train_groups, test_x, test_y, folds: int = 4) -> tuple[np.ndarray, float]:
    """Held-out fit of a ridge regression of y on x (both standardised on the training rows; penalty on the
    standardised weights, chosen from PENALTIES by cross-validation over `folds` folds of whole training groups,
    the episodes; each test feature clipped to its training range, as a rarely active unit of an encoding can lie
    far outside it in a held-out episode): on the test rows, the per-row squared errors and squared deviations
    about the training mean, summed over y's columns, so that R^2 = 1 - SSE / SST over any resampling of the rows.
    Returns them, (2, rows), and the chosen penalty."""
    test_x = np.clip(test_x, train_x.min(0), train_x.max(0))  # no extrapolation beyond the training range
    mean_x, std_x = train_x.mean(0), train_x.std(0) + 1e-8
    mean_y, std_y = train_y.mean(0), train_y.std(0) + 1e-8
    X = np.c_[(train_x - mean_x) / std_x, np.ones(len(train_x))]
    Y = (train_y - mean_y) / std_y

    def solutions(X, Y):  # the ridge weights for every penalty, from one eigendecomposition of X^T X
        eigenvalues, V = np.linalg.eigh(X.T @ X)
        projected = V.T @ (X.T @ Y)
        return [V @ (projected / (eigenvalues + penalty * len(X))[:, None]) for penalty in PENALTIES]

    fold = np.unique(train_groups, return_inverse=True)[1] % folds
    validation_error = np.zeros(len(PENALTIES))
    for k in range(folds):
        held = fold == k
        for p, weights in enumerate(solutions(X[~held], Y[~held])):
            validation_error[p] += ((Y[held] - X[held] @ weights) ** 2).sum()
    best = int(validation_error.argmin())
    weights = solutions(X, Y)[best]
    predicted = np.c_[(test_x - mean_x) / std_x, np.ones(len(test_x))] @ weights
    target = (test_y - mean_y) / std_y
    return np.stack([((target - predicted) ** 2).sum(1), (target**2).sum(1)]), float(PENALTIES[best])


def probe(recording: dict, hidden: list[np.ndarray], test_fraction: float = 0.25, reps: int = 1000) -> list[dict]:
    """Per agent i: how well the unobserved part of the state is predicted, on held-out episodes (the last
    quarter by index), from (a) o^i alone and (b) o^i with the message input of its policy layer, and, as the
    control, from (c) o^i with the agent's own encoding e^i (256 nonlinear features of o^i alone) and (d) all three:
    a rich function of o^i can predict much of the rest (the gait couples the joints), so the messages carry what
    o^i does not only where (d) clears (c). R^2 of each, and the gains (b) - (a) and (d) - (c) with 95 % bootstrap
    intervals over the held-out episodes. Each fit's ridge penalty is cross-validated on the training episodes, so
    that features too many for the rows (256 on predator-prey's short episodes) shrink instead of overfitting."""
    episode = recording["episode"]
    test = episode >= np.quantile(np.unique(episode), 1 - test_fraction)
    rng, results = np.random.default_rng(0), []
    test_episodes = np.unique(episode[test])
    by_episode = [np.flatnonzero(episode[test] == e) for e in test_episodes]
    for i, columns in enumerate(hidden):
        obs, message, target = recording["obs"][:, i], recording["message"][:, i], recording["state"][:, columns]
        encoding = recording["encoding"][:, i]
        features = (obs, np.c_[obs, message], np.c_[obs, encoding], np.c_[obs, encoding, message])
        fits, penalties = zip(*(ridge_r2(x[~test], target[~test], episode[~test], x[test], target[test])
                                for x in features))

        def gains(rows):  # (b) - (a), (d) - (c)
            a, b, c, d = (1 - fit[0][rows].sum() / fit[1][rows].sum() for fit in fits)
            return b - a, d - c

        resampled = np.array([gains(np.concatenate([by_episode[k] for k in pick]))
                              for pick in (rng.integers(len(by_episode), size=len(by_episode)) for _ in range(reps))])
        (lo, beyond_lo), (hi, beyond_hi) = np.percentile(resampled, [2.5, 97.5], axis=0)
        a, b, c, d = (float(1 - fit[0].sum() / fit[1].sum()) for fit in fits)
        results.append({"agent": i, "unobserved": len(columns), "r2_obs": a, "r2_obs_and_message": b,
                        "difference": b - a, "lo": float(lo), "hi": float(hi), "r2_obs_and_own_encoding": c,
                        "r2_all": d, "beyond_own_encoding": d - c, "beyond_lo": float(beyond_lo),
                        "beyond_hi": float(beyond_hi), "penalties": list(penalties)})
    return results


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
    module, actor, saved = load_actor(args.model, device, args.script)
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
    floor = []
    for seed in args.noise_floor:
        mean, _ = evaluate(module, actor, saved, episodes, seed, device)
        floor.append(mean)
        print(f"{args.model} ({task}, messages own, evaluation seed {seed}): return {mean:.1f} over {episodes} "
              f"episodes")
    if args.probe:
        if episodes < 8:
            raise SystemExit(f"error: --probe holds out the last quarter of the episodes: give --eval-episodes 8 or "
                             f"more (32 by default), not {episodes}")
        hidden = unobserved(task)
        if hidden is None:
            print(f"--probe: on {task} every agent observes the whole state: nothing is unobserved to probe for")
            record.write_text_atomic(args.probe, json.dumps({"model": args.model, "task": task, "unobserved": None}))
        else:
            recording = record_episodes(actor, task, episodes, args.seed, device, saved["obs_convention"])
            agents = probe(recording, hidden)
            for a in agents:
                print(f"agent {a['agent']}: R^2 of its {a['unobserved']} unobserved state entries from o^i "
                      f"{a['r2_obs']:.3f}, from o^i and the message input {a['r2_obs_and_message']:.3f} (difference "
                      f"{a['difference']:+.3f} [{a['lo']:+.3f}, {a['hi']:+.3f}]); from o^i and its own encoding "
                      f"{a['r2_obs_and_own_encoding']:.3f}, and the message beside them {a['r2_all']:.3f} (difference "
                      f"{a['beyond_own_encoding']:+.3f} [{a['beyond_lo']:+.3f}, {a['beyond_hi']:+.3f}])")
            record.write_text_atomic(args.probe, json.dumps({"model": args.model, "task": task, "episodes": episodes,
                                                             "seed": args.seed, "communicates": actor.comm is not None,
                                                             "agents": agents}, indent=1))
    if args.attention_map:
        weights = torch.as_tensor(record_episodes(actor, task, episodes, args.seed, device,
                                                  saved["obs_convention"])["attention"])
        entropy = -(weights * weights.clamp_min(1e-12).log()).sum(-1).mean(0)  # per receiving agent, in nats
        draw_attention_map(args.attention_map, weights.mean(0).numpy(), entropy.numpy(), envs.agent_names(task),
                           f"{run_folder_name(args.model)}: {episodes} episodes")
        print(f"wrote {args.attention_map}: mean attention weights (rows: who listens) and attention entropy")
    if args.output:
        written = {"model": args.model, "task": task, "episodes": episodes, "seed": args.seed,
                   "evaluations": evaluations}
        if args.noise_floor:
            written["noise_floor"] = {"seeds": list(args.noise_floor), "own": floor}
        record.write_text_atomic(args.output, json.dumps(written, indent=1))


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    main(args)
