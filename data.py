"""Offline multi-agent datasets: roll out, cache, mix, describe, sample, and load the published formats.

    dataset = data.load("hc-k1", "e-m2")          # built from policies/<task>/ the first time, then cached
    buffer = data.ReplayBuffer(dataset, device)   # moves to the device once
    batch = buffer.sample(128)                    # dict of tensors: state, obs, action, reward, done, next_*

    python data.py --task hc-k1 --dataset e-m2 [--histogram returns.png]   # the dataset card

Layout. A dataset is a list of rows; each episode of L steps has L + 1 rows, the last holding the
observation after its final step (no action). A transition is a row that is not such a final row, and
its next observation is the following row. Per row: state (S,), obs (N, obs_dim), action (N, act_dim),
team reward, and the end of the episode as two facts, terminated and truncated (a time limit is not a
terminal). Published files are read as their official loaders read them (load_hdf5): in OMIGA's and B3C's, a
row with d = 1 is an episode's final row, whose reward counts in the episode's return but starts no transition.

Qualities (the paper's section 4.1): e, m, mr, m1, m2 are rolled out of the shipped behaviour policies
(policies/<task>/<quality>.pt; mr from the series policies/<task>/mr/*.pt); me (OMIGA) is e and m
whole; e-m1, e-m2, m1-m2, e-m (B3C) take the first half of each part's episodes.
"""

import contextlib
import glob
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch

try:
    import fcntl
except ImportError:  # Windows: no build lock, so concurrent runs may each build a missing dataset
    fcntl = None

import envs
import mappo

MIXTURES = {"me": (("e", "m"), 1.0), "e-m1": (("e", "m1"), 0.5), "e-m2": (("e", "m2"), 0.5),
            "m1-m2": (("m1", "m2"), 0.5), "e-m": (("e", "m"), 0.5)}
QUALITIES = ("e", "m", "mr", "m1", "m2")
POLICY_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "policies")
FIELDS = ("state", "obs", "action", "reward", "terminated", "truncated", "last")


def cache_dir() -> str:
    """Where built datasets are cached: $CODA_DATA_DIR, else ~/.cache/coda."""
    return os.environ.get("CODA_DATA_DIR", os.path.join(os.path.expanduser("~"), ".cache", "coda"))


def default_episodes(task: str) -> int:
    """1000 episodes (about 1M transitions) for MaMuJoCo. Predator-prey episodes are 50 steps, so 20000
    episodes give the same 1M transitions to learn from."""
    return 20_000 if envs.parse_task(task)[0] == "pp" else 1000


@dataclass
class Dataset:
    """Rows of an offline dataset (see the module docstring)."""

    state: np.ndarray  # (R, S) float32
    obs: np.ndarray  # (R, N, obs_dim) float32
    action: np.ndarray  # (R, N, act_dim) float32, zero on final rows
    reward: np.ndarray  # (R,) float32, reward of the transition starting at this row (final rows: see episode_returns)
    terminated: np.ndarray  # (R,) bool
    truncated: np.ndarray  # (R,) bool
    last: np.ndarray  # (R,) bool, row is an episode's final observation (not a transition)
    info: dict = field(default_factory=dict)  # how it was made; "obs_convention": "omiga" for published files

    def __post_init__(self):
        rows = len(self.reward)
        for name in FIELDS:
            if len(getattr(self, name)) != rows:
                raise ValueError(f"dataset field {name!r} has {len(getattr(self, name))} rows, expected {rows}")

    @property
    def transitions(self) -> np.ndarray:
        """Row indices of the transitions: rows that are not final rows and have a next row."""
        rows = np.flatnonzero(~self.last)
        return rows[rows + 1 < len(self.last)]

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return of every complete episode (those ending terminated or truncated): the sum of the
        rewards on all its rows. A final row holds 0 in our datasets; a published file's final row keeps the
        reward recorded on it, which the official loaders count in the dataset's mean and max return."""
        cumulative = np.concatenate([[0.0], np.cumsum(self.reward, dtype=np.float64)])
        parts = self.episodes()
        return cumulative[[p.stop for p in parts]] - cumulative[[p.start for p in parts]]

    def episodes(self) -> list[slice]:
        """Row slices of the episodes, final rows included."""
        ends = np.flatnonzero((self.terminated | self.truncated) & ~self.last)
        stops = [e + 2 if e + 1 < len(self.last) and self.last[e + 1] else e + 1 for e in ends]
        return [slice(a, b) for a, b in zip([0] + stops[:-1], stops)]

    def first_episodes(self, fraction: float) -> "Dataset":
        parts = self.episodes()
        return self.rows(slice(0, parts[int(round(len(parts) * fraction)) - 1].stop))

    def rows(self, index) -> "Dataset":
        return Dataset(**{name: getattr(self, name)[index] for name in FIELDS}, info=dict(self.info))


def random_dataset(task: str, episodes: int, episode_length: int, seed: int = 0) -> Dataset:
    """Random rows with the task's shapes (for benchmarks and tests that only need the sizes)."""
    env = envs.make(task, 1)
    rng = np.random.default_rng(seed)
    L, R = episode_length, episodes * (episode_length + 1)
    last = np.zeros(R, bool)
    last[L::L + 1] = True
    truncated = np.roll(last, -1)
    return Dataset(state=rng.normal(size=(R, env.state_dim)).astype(np.float32),
                   obs=rng.normal(size=(R, env.n_agents, env.obs_dim)).astype(np.float32),
                   action=rng.uniform(-1, 1, (R, env.n_agents, env.act_dim)).astype(np.float32) * ~last[:, None, None],
                   reward=rng.normal(size=R).astype(np.float32) * ~last, terminated=np.zeros(R, bool),
                   truncated=truncated, last=last, info={"task": task, "random": True})


def concatenate(parts: list[Dataset], info: dict) -> Dataset:
    return Dataset(**{name: np.concatenate([getattr(p, name) for p in parts]) for name in FIELDS}, info=info)


# ---------------------------------------------------------------------------------------------------
# behaviour policies and rollouts


def rollout(task: str, policy_paths: list[str], episodes: int, seed: int, progress: bool = True) -> Dataset:
    """Stochastic rollouts of behaviour policies: `episodes` split evenly over `policy_paths` (a series
    for medium-replay), each policy's share split evenly over parallel environments (50 MaMuJoCo robots,
    or 1000 predator-prey worlds, which step together in numpy)."""
    num_envs = 1000 if envs.parse_task(task)[0] == "pp" else 50
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the policy's forward pass is tiny: a second thread only waits (3x slower, 2 busy cores)
    try:
        with torch.random.fork_rng(devices=[]):  # loading a policy builds a network: leave the caller's stream alone
            return _rollout(task, policy_paths, episodes, seed, num_envs, progress)
    finally:
        torch.set_num_threads(threads)
        if progress:  # end the progress line, however the rollout ended (Ctrl-C included)
            print(file=sys.stderr)


def _rollout(task, policy_paths, episodes, seed, num_envs, progress) -> Dataset:
    parts, start = [], time.time()
    shares = np.diff(np.linspace(0, episodes, len(policy_paths) + 1).round().astype(int))
    for p, (path, share) in enumerate(zip(policy_paths, shares)):
        actor, snapshot = mappo.load_policy(path)
        if snapshot["task"] != task:
            raise ValueError(f"policy {path} was trained on task {snapshot['task']!r}, not {task!r}")
        E = min(num_envs, share)
        quota = np.diff(np.linspace(0, share, E + 1).round().astype(int))  # episodes per environment
        env = envs.make(task, E, seed=seed + 1000 * p)
        noise = torch.Generator().manual_seed(seed + 1000 * p)
        obs, state = env.reset()
        # Preallocated step arrays (T, E, ...): no environment needs more than quota x episode_limit steps,
        # and pages never written are never resident. (Keeping one small array per step fragments the heap.)
        T_max = int(quota.max()) * env.episode_limit
        steps = {"state": np.empty((T_max,) + state.shape, np.float32),
                 "obs": np.empty((T_max,) + obs.shape, np.float32),
                 "action": np.empty((T_max, E, env.n_agents, env.act_dim), np.float32),
                 "reward": np.empty((T_max, E), np.float32), "terminated": np.empty((T_max, E), bool),
                 "truncated": np.empty((T_max, E), bool), "recording": np.empty((T_max, E), bool)}
        finals = {}  # (step, env) -> (final state, final observation) of each recorded episode
        t, finished, shown = 0, np.zeros(E, int), 0.0
        while (finished < quota).any():
            with torch.no_grad():
                mean, std = actor(torch.from_numpy(obs))
                action = (mean + std * torch.randn(mean.shape, generator=noise)).clamp(-1, 1).numpy()
            next_obs, next_state, reward, terminated, truncated, info = env.step(action)
            recording = finished < quota
            for name, value in (("state", state), ("obs", obs), ("action", action), ("reward", reward),
                                ("terminated", terminated), ("truncated", truncated), ("recording", recording)):
                steps[name][t] = value
            for e in np.flatnonzero((terminated | truncated) & recording):
                finals[t, e] = info["final_state"][e].copy(), info["final_obs"][e].copy()
            finished += (terminated | truncated) & recording
            obs, state, t = next_obs, next_state, t + 1
            if progress and (time.time() - shown > 2 or not (finished < quota).any()):
                shown = time.time()
                print(f"\r  policy {p + 1}/{len(policy_paths)}: {finished.sum()}/{share} episodes "
                      f"({time.time() - start:.0f} s)", end="", file=sys.stderr, flush=True)
        env.close()
        steps = {k: v[:t].swapaxes(0, 1) for k, v in steps.items()}  # (E, T, ...) views
        parts += [_episode_rows(steps, finals, e) for e in range(E)]
    return concatenate(parts, {"task": task, "policies": [os.path.basename(p) for p in policy_paths],
                               "episodes": int(episodes), "seed": int(seed)})


def _episode_rows(steps: dict, finals: dict, e: int) -> Dataset:
    """Rows of environment e: its recorded steps, with a final row after each step that ended an episode."""
    t = np.flatnonzero(steps["recording"][e])
    ended = t[steps["terminated"][e, t] | steps["truncated"][e, t]]
    order = np.argsort(np.concatenate([2 * t, 2 * ended + 1]))  # a final row follows its episode's last step

    def rows(step_values, final_values):
        return np.concatenate([step_values, final_values])[order]

    def zeros(x):
        return np.zeros((len(ended),) + x.shape[2:], x.dtype)

    final_state = np.array([finals[s, e][0] for s in ended], np.float32)
    final_state = final_state.reshape((len(ended),) + steps["state"].shape[2:])
    final_obs = np.array([finals[s, e][1] for s in ended], np.float32).reshape((len(ended),) + steps["obs"].shape[2:])
    return Dataset(state=rows(steps["state"][e, t], final_state), obs=rows(steps["obs"][e, t], final_obs),
                   action=rows(steps["action"][e, t], zeros(steps["action"])),
                   reward=rows(steps["reward"][e, t], zeros(steps["reward"])),
                   terminated=rows(steps["terminated"][e, t], zeros(steps["terminated"])),
                   truncated=rows(steps["truncated"][e, t], zeros(steps["truncated"])),
                   last=rows(np.zeros(len(t), bool), np.ones(len(ended), bool)))


# ---------------------------------------------------------------------------------------------------
# cache


def save(dataset: Dataset, path: str):
    """Write atomically: a file at `path` is always complete."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **{name: getattr(dataset, name) for name in FIELDS}, info=np.array(json.dumps(dataset.info)))
        os.replace(tmp, path)
    except BaseException:  # a full disk or Ctrl-C mid-write: no half-written cache file stays
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def load_npz(path: str) -> Dataset:
    """A dataset saved by `save`; raises ValueError naming what is missing or damaged."""
    try:
        f = np.load(path, allow_pickle=False)
    except Exception:  # not a zip at all: numpy then takes it for a pickle, which is never loaded here
        raise ValueError(f"{path} is damaged: not an .npz archive (a zip of .npy arrays)") from None
    try:
        with f:
            missing = [name for name in FIELDS + ("info",) if name not in f.files]
            if missing:
                raise ValueError(f"{path} lacks the keys {missing}; it was not written by data.save")
            arrays = {name: f[name] for name in FIELDS}
            info = json.loads(str(f["info"]))
    except ValueError as error:
        if str(error).startswith(path):
            raise
        raise ValueError(f"{path} is damaged ({error})") from None  # e.g. an array that asks for pickle
    except Exception as error:  # truncated zip, bad CRC, ...
        raise ValueError(f"{path} is damaged ({type(error).__name__}: {error})") from error
    refuse_non_finite(arrays, path)
    return Dataset(**arrays, info=info)


def policy_paths(task: str, quality: str) -> list[str]:
    folder = os.path.join(POLICY_DIR, task)
    paths = sorted(glob.glob(os.path.join(folder, "mr", "*.pt"))) if quality == "mr" else \
        [p for p in [os.path.join(folder, f"{quality}.pt")] if os.path.exists(p)]
    if not paths:
        shipped = sorted(os.path.basename(p) for p in glob.glob(os.path.join(folder, "*")))
        raise FileNotFoundError(f"no behaviour policy for {task!r} quality {quality!r} in {folder} "
                                f"(found: {shipped or 'nothing'}); train one with mappo.py "
                                f"(docs/behaviour_policies.md)")
    return paths


def build(task: str, quality: str, episodes: int | None = None, seed: int = 0) -> Dataset:
    """A base quality rolled out of the shipped policies, cached under cache_dir(); a damaged cache file
    is reported and rebuilt, never used."""
    episodes = episodes or default_episodes(task)
    paths = policy_paths(task, quality)
    digest = hashlib.sha256(b"".join(open(p, "rb").read() for p in paths)).hexdigest()[:12]
    path = os.path.join(cache_dir(), f"{task}-{quality}-{episodes}ep-seed{seed}-{digest}.npz")
    # Only a build takes the lock: a second run that needs the dataset waits, then loads the file. A cached
    # file is loaded without it, so a read-only cache folder works.
    with contextlib.nullcontext() if os.path.exists(path) else _exclusive(f"{path}.lock"):
        if os.path.exists(path):
            try:
                return load_npz(path)
            except ValueError as error:
                print(f"warning: {error}; rebuilding it", file=sys.stderr)
        print(f"building {task} {quality}: {episodes} episodes from {len(paths)} "
              f"polic{'y' if len(paths) == 1 else 'ies'} -> {path}", file=sys.stderr)
        dataset = rollout(task, paths, episodes, seed)
        save(dataset, path)
        dataset.info["built"] = True  # not saved: a run records whether it rolled its dataset out or read it
        return dataset


@contextlib.contextmanager
def _exclusive(lock_path: str):
    """An advisory file lock, released when the holder exits or dies."""
    os.makedirs(os.path.dirname(os.path.abspath(lock_path)), exist_ok=True)
    with open(lock_path, "w") as lock:
        if fcntl:
            fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def unknown_dataset(dataset: str) -> ValueError:
    return ValueError(f"unknown dataset {dataset!r}: use a quality {QUALITIES}, a mixture {tuple(MIXTURES)}, "
                      f"or a path to a .npz or .hdf5 file")


def is_vault(dataset: str) -> bool:
    """An OG-MARL Vault is named <name>.vlt/<uid>."""
    return os.path.basename(os.path.dirname(os.path.normpath(dataset))).endswith(".vlt")


def check(task: str, dataset: str):
    """Whether `load(task, dataset)` can start, without building anything: the task is known, a file exists,
    and a dataset name has every behaviour policy it is rolled out of. Raises ValueError with one line."""
    envs.parse_task(task)
    if dataset.endswith((".hdf5", ".h5", ".npz")):
        if not os.path.isfile(dataset):
            raise ValueError(f"--dataset {dataset}: no such file")
        return
    if os.path.normpath(dataset).endswith(".vlt") and os.path.isdir(dataset):
        uids = sorted(name for name in os.listdir(dataset) if os.path.isdir(os.path.join(dataset, name)))
        raise ValueError(f"--dataset {dataset}: an OG-MARL Vault; give one of its datasets, <name>.vlt/<uid>: "
                         f"{', '.join(os.path.join(dataset, uid) for uid in uids) or 'it holds none'}")
    if is_vault(dataset):
        if not os.path.isfile(os.path.join(dataset, "metadata.json")):
            raise ValueError(f"--dataset {dataset}: no Vault there (no metadata.json); give <name>.vlt/<uid>")
        return
    if dataset not in MIXTURES and dataset not in QUALITIES:
        raise unknown_dataset(dataset)
    for quality in MIXTURES[dataset][0] if dataset in MIXTURES else (dataset,):
        try:
            policy_paths(task, quality)
        except FileNotFoundError as error:
            raise ValueError(f"--dataset {dataset} needs the {quality!r} behaviour policy of {task!r}: "
                             f"{error}") from None


def refuse_unusable(dataset: Dataset, source: str):
    """A file with no rows, or with no episode end, has no transitions or no return to normalise scores by."""
    if len(dataset.reward) == 0:
        raise ValueError(f"{source} holds no rows")
    if not len(dataset.episode_returns()):
        raise ValueError(f"{source} has no episode end (no row is terminated or truncated), so no episode "
                         f"return to normalise scores by")


def load(task: str, dataset: str, episodes: int | None = None, seed: int = 0) -> Dataset:
    """A paper dataset by quality or mixture name, or a file (.npz of `save`, a published .hdf5, or an OG-MARL
    Vault <name>.vlt/<uid>)."""
    envs.parse_task(task)  # unknown task: clear error first
    if dataset.endswith((".hdf5", ".h5")) or is_vault(dataset):
        loaded = load_vault(dataset, task) if is_vault(dataset) else load_hdf5(dataset, task)
        refuse_unusable(loaded, dataset)
        return loaded
    if dataset.endswith(".npz"):
        loaded = load_npz(dataset)
        refuse_unusable(loaded, dataset)
        _check_dims(loaded, task, dataset)
        return loaded
    if dataset in MIXTURES:
        names, fraction = MIXTURES[dataset]
        parts = [build(task, name, episodes, seed).first_episodes(fraction) for name in names]
        return concatenate(parts, {"task": task, "mixture": dataset, "fraction": fraction,
                                   "built": any(part.info.get("built", False) for part in parts)})
    if dataset in QUALITIES:
        return build(task, dataset, episodes, seed)
    raise unknown_dataset(dataset)


def _check_dims(dataset: Dataset, task: str, source: str):
    env = _sizes(task)
    expected = {"state": (env.state_dim,), "obs": (env.n_agents, env.obs_dim), "action": (env.n_agents, env.act_dim)}
    for name, shape in expected.items():
        got = getattr(dataset, name).shape[1:]
        if got != shape and not (name == "obs" and dataset.info.get("obs_convention", "raw") != "raw"):
            raise ValueError(f"{source}: {name} has per-row shape {got} but task {task!r} needs {shape}; "
                             f"is it a dataset of another task?")


def _sizes(task: str):
    env = envs.make(task, 1)
    env.close()
    return env


# ---------------------------------------------------------------------------------------------------
# published formats


def omiga_obs(state: np.ndarray, n_agents: int) -> np.ndarray:
    """OMIGA's fully observable observation: concat(state, one_hot(i)) z-scored by its own mean and std."""
    ids = np.broadcast_to(np.eye(n_agents, dtype=np.float32), state.shape[:-1] + (n_agents, n_agents))
    x = np.concatenate([np.broadcast_to(state[..., None, :], ids.shape[:-1] + state.shape[-1:]), ids], -1)
    return (x - x.mean(-1, keepdims=True)) / (x.std(-1, keepdims=True) + 1e-8)


# Gym's Ant-v2 observation, which the OMIGA and OG-MARL Ant data hold: qpos[2:] (13), qvel (14), then the clipped
# contact forces of all 14 bodies, the world body first (84): 111. Ant-v5's (envs.py) leaves the world body out: 105.
ANT_V2_STATE, ANT_WORLD_FORCES = 111, slice(27, 33)
# What a policy observes, by the convention of its data: raw (the environment's), omiga (omiga_obs of the state),
# and OMIGA's Ant data: omiga_obs of the Ant-v2 layout, with the contact forces as the data holds them (under
# MuJoCo 2.0 with mujoco-py they were all zero, openai/gym issue 1541) or zeroed
OBS_CONVENTIONS = ("raw", "omiga", "omiga-ant-v2", "omiga-ant-v2-zero-forces")


def ant_v2_state(state: np.ndarray, zero_forces: bool) -> np.ndarray:
    """Ant-v5's state (..., 105) in Ant-v2's layout (..., 111): the world body's (always zero) forces put back."""
    forces = np.zeros(state.shape[:-1] + (6,), state.dtype)
    v2 = np.concatenate([state[..., :ANT_WORLD_FORCES.start], forces, state[..., ANT_WORLD_FORCES.start:]], -1)
    if zero_forces:
        v2[..., ANT_WORLD_FORCES.start:] = 0
    return v2


def observation(state: np.ndarray, n_agents: int, convention: str) -> np.ndarray:
    """What every agent of a policy trained in a published `convention` observes of the state (..., S)."""
    if convention == "omiga":
        return omiga_obs(state, n_agents)
    if convention in ("omiga-ant-v2", "omiga-ant-v2-zero-forces"):
        return omiga_obs(ant_v2_state(state, convention.endswith("zero-forces")), n_agents)
    raise ValueError(f"unknown observation convention {convention!r}: {OBS_CONVENTIONS}")


def raw_state(z: np.ndarray, n_agents: int) -> np.ndarray:
    """The state (..., S) back from OMIGA's per-agent vectors z (..., N, S + N), the inverse of omiga_obs.

    Agent 0's vector is (x - mu) / sigma with x = concat(state, one_hot(0)); its id entries hold x = 1 (its own)
    and x = 0 (agent 1's), so sigma = 1 / (z_own - z_other) and mu = -sigma z_other."""
    S = z.shape[-1] - n_agents
    own, other = z[..., 0, S:S + 1], z[..., 0, S + 1:S + 2]
    sigma = 1 / (own - other)
    return z[..., 0, :S] * sigma - other * sigma


def with_omiga_obs(dataset: Dataset, task: str) -> Dataset:
    """One of our fully observable datasets in the official convention: every agent observes omiga_obs(state)."""
    kind, *rest = envs.parse_task(task)
    if kind == "pp" or rest[1] is not None:
        raise ValueError(f"the omiga observation convention is for fully observable tasks (hop, ant, hc, sw); "
                         f"{task!r} is partially observable: use the raw convention")
    if dataset.info.get("obs_convention", "raw") != "raw":
        return dataset
    n_agents = dataset.obs.shape[1]
    return Dataset(**{name: getattr(dataset, name) for name in FIELDS if name != "obs"},
                   obs=omiga_obs(dataset.state, n_agents).astype(np.float32),
                   info=dataset.info | {"obs_convention": "omiga"})


def refuse_non_finite(arrays: dict, source: str):
    """A ValueError naming the first key and row that hold NaN or inf."""
    for name, x in arrays.items():
        if np.issubdtype(x.dtype, np.floating):
            bad = ~np.isfinite(x.reshape(len(x), -1)).all(1) if len(x) else np.zeros(0, bool)
            if bad.any():
                raise ValueError(f"{source}: key {name!r} holds NaN or inf, first in row {int(np.argmax(bad))} "
                                 f"(of {len(x)}); repair the file or rebuild the dataset")


def load_hdf5(path: str, task: str) -> Dataset:
    """Official OMIGA (consecutive rows, `d` ends episodes) or B3C (one row per episode) HDF5 files.

    OMIGA files are read as the official loader reads them: a row with d = 1 is the final observation of its
    episode (the transition into it is terminal, and none starts from it) and the next row starts a new
    episode. Their `s` may be OMIGA's per-agent z-scored concat(state, one_hot(i)) (T, N, S + N), as the
    published files hold: the raw state is recovered exactly (raw_state) for the critics and mixers. A raw
    `s`, (T, S) or per agent (T, N, S), is read as it is. B3C files (D, T, ...) are read the same way, each
    episode's steps after its d = 1 step dropped as padding. The d = 1 row's reward counts in its episode's
    return (the dataset's mean and max, for R* and the normalised score), as both official loaders count it."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in ("s", "o", "a", "r", "d") if k not in f]
            if missing:
                raise ValueError(f"{path}: missing keys {missing}; OMIGA and B3C files hold s, o, a, r, d")
            s, o, a, r, d = (np.asarray(f[k], np.float32) for k in ("s", "o", "a", "r", "d"))
    except (OSError, KeyError, TypeError) as error:  # truncated or not HDF5 at all: h5py's own errors
        reason = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise ValueError(f"{path} is damaged: not a readable HDF5 file ({reason})") from None
    return published_rows(s, o, a, r, d, task, path)


def published_rows(s, o, a, r, d, task: str, path: str) -> Dataset:
    """The rows of a published file's arrays (see load_hdf5): B3C's when o is (D, T, N, obs), else OMIGA's."""
    refuse_non_finite({"s": s, "o": o, "a": a, "r": r, "d": d}, path)
    env = _sizes(task)
    N, S = env.n_agents, env.state_dim
    if o.ndim == 4:  # B3C: one row per episode, (D, T, ...)
        if s.ndim == 4:
            s = s[:, :, 0]
        d = d.reshape(d.shape[0], -1)
        ends_per_episode = d.sum(1)
        if not (ends_per_episode == 1).all():
            bad = int(np.flatnonzero(ends_per_episode != 1)[0])
            raise ValueError(f"{path}: episode {bad} has {ends_per_episode[bad]:.0f} steps with d=1; a B3C file "
                             f"has exactly one")
        keep = (np.cumsum(d, 1) - d == 0).reshape(-1)  # steps up to and including the end; the rest is padding
        s, o, a, r, d = (x.reshape((-1,) + x.shape[2:])[keep] for x in (s, o, a, r.reshape(d.shape + (-1,)), d))
        fmt = "b3c"
    else:
        fmt = "omiga"
        if s.ndim == 3 and s.shape[1:] == (N, S + N):  # the published per-agent z-scored vectors
            s = raw_state(s, N)
        elif s.ndim == 3 and s.shape[1:] == (N, S):  # a raw state repeated per agent
            s = s[:, 0]
        elif s.ndim == 2 and s.shape[1] == S + N and o.shape[1:] == (N, S + N):  # OG-MARL's infos.state:
            s = raw_state(o, N)  # one agent's z-scored vector; the state comes back exactly from the observations
    ant_v2 = envs.parse_task(task)[1] == "ant" and o.ndim == 3 and o.shape[1:] == (N, ANT_V2_STATE + N)
    zero_forces = False
    if ant_v2:  # OMIGA's Ant layout (see ANT_V2_STATE): the state without the world body's forces
        v2 = raw_state(o, N)
        zero_forces = not v2[:, ANT_WORLD_FORCES.start:].any()
        s = np.delete(v2, np.r_[ANT_WORLD_FORCES], axis=1)
    r, d = r.reshape(-1), d.reshape(-1)
    for name, x, shape in (("o", o, (N,)), ("a", a, (N, env.act_dim)), ("s", s, (S,))):
        if x.shape[1:1 + len(shape)] != shape or len(x) != len(r):
            expected = f"({len(r)}, {', '.join(map(str, shape))}"
            raise ValueError(f"{path}: key {name!r} has shape {x.shape}, expected {expected}"
                             f"{', ...' if name == 'o' else ''}) for task {task!r}"
                             f"{f' (or ({len(r)}, {N}, {S + N}) in OMIGA convention)' if name == 's' else ''}"
                             f"; is it a file of another task?")
    info = {"task": task, "source": os.path.basename(path), "format": fmt}
    if ant_v2:  # evaluation must feed the policy observation(state, N, this convention)
        info["obs_convention"] = "omiga-ant-v2-zero-forces" if zero_forces else "omiga-ant-v2"
    elif fmt == "omiga" and o.shape[-1] == S + N:
        info["obs_convention"] = "omiga"  # evaluation must feed omiga_obs(state) to the policy
    elif o.shape[-1] != env.obs_dim:
        raise ValueError(f"{path}: observations have {o.shape[-1]} values per agent; task {task!r} has {env.obs_dim}"
                         + (f" (or {S + N} in OMIGA's convention)" if fmt == "omiga" else ""))
    # as both official loaders read it: a d = 1 row is a final row (it starts no transition, and its reward
    # counts in its episode's return), and the transition into it is terminal
    done = d.astype(bool)
    terminated = np.append(done[1:], False) & ~done
    return Dataset(state=s, obs=o, action=a * ~done[:, None, None], reward=r, terminated=terminated,
                   truncated=np.zeros_like(done), last=done, info=info)


VAULT_KEYS = {"observations": "o", "actions": "a", "rewards": "r", "terminals": "d", "truncations": "d",
              "infos.state": "s"}  # the leaves of an OG-MARL Vault and what they are in OMIGA's files


def load_vault(path: str, task: str) -> Dataset:
    """An OG-MARL Vault, `<name>.vlt/<uid>` as flashbax writes it: metadata.json (the shape and dtype of every
    leaf), one zarr array per leaf (B, time, ...) in an OCDBT key-value store, and `vault_index`, the length
    of the time axis written so far. Read with tensorstore alone (no JAX, no flashbax), cut at vault_index,
    each batch entry's sequence after the other, and then read as an OMIGA file (load_hdf5): a step whose
    terminal or truncation flag is set is an episode's final observation, and OMIGA's z-scored
    observations give back the raw state for the critics and mixers."""
    import tensorstore as ts

    try:
        with open(os.path.join(path, "metadata.json")) as f:
            structure = json.load(f)["structure_shape"]
    except (OSError, ValueError, KeyError) as error:
        raise ValueError(f"{path}: not a Vault (no readable metadata.json with a structure_shape: {error})") from None
    leaves, stack = [], [("", structure)]  # "infos.state" for {"infos": {"state": ...}}
    while stack:
        prefix, tree = stack.pop()
        for key, value in tree.items():
            if isinstance(value, dict):
                stack.append((f"{prefix}{key}.", value))
            else:
                leaves.append(f"{prefix}{key}")
    missing = [key for key in VAULT_KEYS if key not in leaves]
    if missing:
        raise ValueError(f"{path}: the Vault lacks {missing} (it has {sorted(leaves)}); an OMIGA MaMuJoCo Vault "
                         f"holds {sorted(VAULT_KEYS)}")

    def read(name: str, length: int | None = None) -> np.ndarray:
        spec = {"driver": "zarr", "kvstore": {"driver": "ocdbt", "base": f"file://{os.path.abspath(path)}",
                                              "path": f"{name}." if name != "vault_index" else name}}
        store = ts.open(spec).result()
        return np.asarray(store[:, :length].read().result() if length is not None else store.read().result())

    try:
        length = int(read("vault_index")[0])
        arrays = {key: read(key, length) for key in VAULT_KEYS}
    except (ValueError, OSError) as error:  # tensorstore's errors on a damaged store
        reason = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise ValueError(f"{path} is damaged: its arrays cannot be read ({reason[:300]})") from None
    flat = {key: x.reshape((-1,) + x.shape[2:]).astype(np.float32) for key, x in arrays.items()}  # (B T, ...)
    end = (flat["terminals"] + flat["truncations"]).reshape(len(flat["terminals"]), -1).max(1)  # any agent's flag
    team_reward = flat["rewards"].reshape(len(end), -1).mean(1)  # every agent gets the team reward
    return published_rows(flat["infos.state"], flat["observations"], flat["actions"], team_reward, end, task, path)


# ---------------------------------------------------------------------------------------------------
# sampling


class ReplayBuffer:
    """A dataset on the training device, sampled uniformly in batches of transitions.

    `done` is 1 where the next state has no value: a terminal state. By default a time limit is not one,
    and the target bootstraps through it; time_limits_terminal=True treats every episode end as terminal,
    as the official OMIGA and B3C loaders do.

    All fields of a row sit side by side in one (R, F) tensor, so a batch is two gathers (the rows and
    the rows after them) and every field is a view of those."""

    def __init__(self, dataset: Dataset, device: torch.device | str = "cpu", seed: int = 0,
                 time_limits_terminal: bool = False):
        self.device = torch.device(device)
        R = len(dataset.reward)
        # done masks the bootstrap: at a true terminal only, or (the official loaders) at every episode end
        done = dataset.terminated | dataset.truncated if time_limits_terminal else dataset.terminated
        fields = {"state": dataset.state, "obs": dataset.obs, "action": dataset.action,
                  "reward": dataset.reward, "done": done}
        self.shapes = {name: x.shape[1:] for name, x in fields.items()}
        columns = [torch.as_tensor(np.asarray(x, np.float32).reshape(R, -1)) for x in fields.values()]
        self.rows = torch.cat(columns, 1).to(self.device)  # (R, F)
        self.slices, start = {}, 0
        for name, column in zip(fields, columns):
            self.slices[name] = slice(start, start + column.shape[1])
            start += column.shape[1]
        self.transitions = torch.as_tensor(dataset.transitions).to(self.device)
        self.generator = torch.Generator(self.device).manual_seed(seed)
        returns = dataset.episode_returns()
        self.return_mean, self.return_max = float(returns.mean()), float(returns.max())

    def _fields(self, rows: torch.Tensor, names) -> dict[str, torch.Tensor]:
        B = rows.shape[0]
        return {name: rows[:, self.slices[name]].view((B,) + self.shapes[name]) for name in names}

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        pick = torch.randint(len(self.transitions), (batch_size,), device=self.device, generator=self.generator)
        row = self.transitions[pick]
        batch = self._fields(self.rows[row], ("state", "obs", "action", "reward", "done"))
        following = self._fields(self.rows[row + 1], ("state", "obs"))
        return batch | {"next_state": following["state"], "next_obs": following["obs"]}


# ---------------------------------------------------------------------------------------------------
# dataset card


def fingerprint(dataset: Dataset) -> str:
    """A content hash of the rows: two rollouts of the same policies on different CPUs differ here."""
    digest = hashlib.sha256()
    for name in FIELDS:
        digest.update(np.ascontiguousarray(getattr(dataset, name)).tobytes())
    return digest.hexdigest()[:16]


def card(dataset: Dataset) -> dict:
    returns = dataset.episode_returns()
    return {"episodes": len(returns), "transitions": len(dataset.transitions),
            "return_mean": float(returns.mean()), "return_std": float(returns.std()),
            "return_min": float(returns.min()), "return_max": float(returns.max()),
            "cv": float(returns.std() / abs(returns.mean())) if returns.mean() != 0 else float("nan")}


if __name__ == "__main__":
    import tyro

    @dataclass
    class Args:
        """Build (the first time) and describe an offline dataset."""

        task: str = "hc-k1"
        """task name of envs.py"""
        dataset: str = "e-m2"
        """quality (e, m, mr, m1, m2), mixture (me, e-m1, e-m2, m1-m2, e-m) or a .npz / .hdf5 file"""
        episodes: int | None = None
        """episodes per base quality (default 1000; predator-prey 20000)"""
        seed: int = 0
        """rollout seed"""
        histogram: str | None = None
        """write a PNG histogram of the episode returns to this path"""

    args = tyro.cli(Args)
    data = load(args.task, args.dataset, args.episodes, args.seed)
    stats = card(data)
    print(f"{args.task} {args.dataset}: {stats['episodes']} episodes, {stats['transitions']:,} transitions, "
          f"return {stats['return_mean']:.1f} +- {stats['return_std']:.1f} "
          f"(min {stats['return_min']:.1f}, max {stats['return_max']:.1f}), CV {stats['cv']:.3f}")
    if args.histogram:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.hist(data.episode_returns(), bins=50)
        ax.set(xlabel="episode return", ylabel="episodes", title=f"{args.task} {args.dataset}")
        fig.tight_layout()
        fig.savefig(args.histogram, dpi=100)
        print(f"histogram -> {args.histogram}")
