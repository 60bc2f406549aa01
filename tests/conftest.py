"""Shared fixtures: small untrained behaviour policies and tiny datasets rolled out of them."""

import atexit
import json
import os
import select
import subprocess
import sys
import tempfile

import h5py
import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "study"))  # the study

import data  # noqa: E402
import envs  # noqa: E402
import mappo  # noqa: E402

torch.set_num_threads(1)  # one thread per test process: `-n 2` runs two of them, one per core


def pytest_collection_modifyitems(items):
    """The one-node Slurm test first: it spends most of its minutes waiting on Slurm, so that under
    `-n 2 --dist worksteal` the rest of the suite runs beside it instead of after it."""
    items.sort(key=lambda item: item.path.name != "test_slurm.py")


def write_policy(path, task, seed=0, hidden=16):
    """An untrained mappo.py policy snapshot, as the trainer writes it."""
    torch.manual_seed(seed)
    env = envs.make(task, 1)
    actor = mappo.Actor(env.n_agents, env.obs_dim, env.act_dim, hidden)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    torch.save(mappo.policy_snapshot(actor, mappo.Args(task=task, hidden=hidden), 0, 0.0, 0.0), path)
    return path


@pytest.fixture(scope="session")
def policy_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("policies")
    for quality, seed in (("e", 0), ("m", 1), ("m1", 2), ("m2", 3)):
        for task in ("hc-k1", "hop", "pp-0.5"):
            write_policy(str(root / task / f"{quality}.pt"), task, seed)
    for k in range(3):
        write_policy(str(root / "hop" / "mr" / f"step_{k}.pt"), "hop", 10 + k)
    return str(root)


@pytest.fixture
def cached(policy_dir, tmp_path, monkeypatch):
    """data.load() reads the small policies and caches under a fresh folder."""
    monkeypatch.setattr(data, "POLICY_DIR", policy_dir)
    monkeypatch.setenv("CODA_DATA_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def saved_rollout(policy_dir, tmp_path_factory, task, episodes, name):
    """A dataset rolled out of the small e policy of `task` and saved as .npz, as data.save writes it."""
    dataset = data.rollout(task, [os.path.join(policy_dir, task, "e.pt")], episodes=episodes, seed=0, progress=False)
    path = str(tmp_path_factory.mktemp("datasets") / name)
    data.save(dataset, path)
    return path


@pytest.fixture(scope="session")
def tiny_hck1(policy_dir, tmp_path_factory):
    """A 4-episode hc-k1 dataset (4000 transitions) saved as .npz."""
    return saved_rollout(policy_dir, tmp_path_factory, "hc-k1", 4, "hc-k1-tiny.npz")


@pytest.fixture(scope="session")
def expert_hck1(tmp_path_factory):
    """4 episodes (4000 transitions) of the shipped hc-k1 expert policy (mean return about 3400), as .npz."""
    dataset = data.rollout(
        "hc-k1", [os.path.join(data.POLICY_DIR, "hc-k1", "e.pt")], episodes=4, seed=0, progress=False
    )
    path = str(tmp_path_factory.mktemp("datasets") / "hc-k1-expert.npz")
    data.save(dataset, path)
    return path


@pytest.fixture(scope="session")
def tiny_pp(policy_dir, tmp_path_factory):
    """A 40-episode predator-prey dataset (2000 transitions): 50-step episodes make evaluation cheap."""
    return saved_rollout(policy_dir, tmp_path_factory, "pp-0.5", 40, "pp-tiny.npz")


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Runs a script once per job, each in a forked child of one process per test worker that imported torch and the
# project once (a fresh interpreter spends seconds on imports). A request is one JSON line: the working folder, the
# environment, and the jobs. A job is [argv, at_write], or [argv, at_write, script] to run another script of the
# project than the call's. With at_write = [file, n], the child dies as a SIGKILLed process would (os._exit: nothing
# flushed, nothing cleaned up) right after its n-th rename onto that file, the last step of every atomic write; with
# [file, n, signal name], it sends itself that signal there instead (as Slurm would, at that moment). Child i writes
# stdout and stderr to job<i>.out / job<i>.err in the working folder; the server answers each request with the exit
# statuses as one JSON line.
WARM_SERVER = """
import json, os, runpy, signal, sys, traceback
root = sys.argv[1]
sys.path.insert(0, root)
import torch, torch._dynamo, torch.utils.tensorboard, data, envs  # what a run imports, seconds on their own

def child(i, argv, at_write, script):
    for fd, name in ((1, f"job{i}.out"), (2, f"job{i}.err")):
        os.dup2(os.open(name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
    if at_write:
        replace, seen = os.replace, []
        def replace_then_act(source, target):
            replace(source, target)
            if os.path.basename(target) == at_write[0]:
                seen.append(target)
                if len(seen) == at_write[1]:
                    if len(at_write) == 3:
                        os.kill(os.getpid(), getattr(signal, at_write[2]))
                    else:
                        os._exit(137)
        os.replace = replace_then_act
    sys.argv, code = [script, *argv], 0
    try:
        runpy.run_path(os.path.join(root, script), run_name="__main__")
    except SystemExit as error:  # as the interpreter reports it: a message goes to stderr with status 1
        code = error.code or 0 if isinstance(error.code, (int, type(None))) else print(error.code, file=sys.stderr) or 1
    except BaseException:
        traceback.print_exc()
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)

for line in sys.stdin:
    request, codes = json.loads(line), []
    for i, (argv, at_write, script) in enumerate(request["jobs"]):
        pid = os.fork()
        if pid == 0:
            os.chdir(request["cwd"])
            os.environ.clear()
            os.environ.update(request["env"])
            child(i, argv, at_write, script)
        codes.append(os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]))
    print(json.dumps(codes), flush=True)
"""
_warm_server = []  # this test worker's server and the file of its stderr, started on first use


def run_warm(script: str, jobs: list, cwd) -> list[tuple[int, str, str]]:
    """(exit status, stdout, stderr) of each job, run one after the other in children of WARM_SERVER."""
    if not _warm_server or _warm_server[0].poll() is not None:
        errors = tempfile.TemporaryFile("w+")
        server = subprocess.Popen([sys.executable, "-c", WARM_SERVER, ROOT], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, stderr=errors, text=True)
        atexit.register(server.kill)
        _warm_server[:] = [server, errors]
    server, errors = _warm_server
    jobs = [job + [script] * (3 - len(job)) for job in jobs]
    server.stdin.write(json.dumps({"cwd": str(cwd), "env": dict(os.environ), "jobs": jobs}) + "\n")
    server.stdin.flush()
    ready, _, _ = select.select([server.stdout], [], [], 600)
    answer = server.stdout.readline() if ready else ""
    if not answer:
        server.kill()
        errors.seek(0)
        raise AssertionError(f"the warm server gave no answer in 600 s or ended: {errors.read()[-2000:]}")
    codes = json.loads(answer)
    return [
        (code, open(os.path.join(cwd, f"job{i}.out")).read(), open(os.path.join(cwd, f"job{i}.err")).read())
        for i, code in enumerate(codes)
    ]


def assert_reload_gives_identical_actions(module, learner, buffer, path):
    """Train a few steps, save the actor as a run does, reload it as messages.py does, compare deterministic actions."""
    import messages
    import record

    for _ in range(3):
        learner.update(buffer.sample(16))
    model = {"n_agents": 6, "obs_dim": 4, "act_dim": 1, "obs_convention": "raw", "dataset_return_mean": 1.0}
    record.save_model(path, module.SCRIPT, learner.actor, learner.args, model, iteration=3)
    loaded_module, actor, saved = messages.load_actor(path, torch.device("cpu"))
    obs = torch.randn(7, 6, 4)
    assert loaded_module is module and saved["iteration"] == 3
    assert torch.equal(actor.act(obs), learner.actor.act(obs))


def write_vault(base, leaves: dict, vault_index: int):
    """An OG-MARL Vault as flashbax writes one: metadata.json with every leaf's shape and dtype, each leaf a zarr
    array (B, time, ...) in an OCDBT key-value store under base (named by its path and a dot: "infos.state."),
    the time axis of flashbax's upper bound, and vault_index, the length written."""
    import tensorstore as ts

    os.makedirs(base)
    shapes, dtypes, flat = {}, {}, {}
    stack = [("", leaves, shapes, dtypes)]
    while stack:
        prefix, tree, shape_tree, dtype_tree = stack.pop()
        for key, value in tree.items():
            if isinstance(value, dict):
                shape_tree[key], dtype_tree[key] = {}, {}
                stack.append((f"{prefix}{key}.", value, shape_tree[key], dtype_tree[key]))
            else:
                shape_tree[key], dtype_tree[key], flat[f"{prefix}{key}."] = str(value.shape), value.dtype.name, value
    with open(os.path.join(base, "metadata.json"), "w") as f:
        json.dump({"version": 1.2, "structure_shape": shapes, "structure_dtype": dtypes}, f)

    def spec(name):
        return {"driver": "zarr", "kvstore": {"driver": "ocdbt", "base": f"file://{base}", "path": name}}

    for name, x in flat.items():
        store = ts.open(
            spec(name), dtype=x.dtype.name, shape=(x.shape[0], int(10e12), *x.shape[2:]), create=True
        ).result()
        store[:, : x.shape[1]].write(x).result()
    index = ts.open(spec("vault_index"), dtype="int32", shape=(1,), create=True).result()
    index.write(np.array([vault_index], np.int32)).result()


def write_omiga(path, T=30, n_agents=6, state_dim=17, act_dim=1, drop=None, obs_width=None, form="published"):
    """An OMIGA-layout file of hc: the published form holds s and o both as omiga_obs(state), (T, N, S + N);
    the raw form holds the state (T, S) and the raw observations (T, N, S). d = 1 on rows 9 and 29."""
    rng = np.random.default_rng(0)
    state = rng.normal(size=(T, state_dim)).astype(np.float32) * 3 + 1
    if form == "published":
        s = o = data.omiga_obs(state, n_agents)
    else:
        s, o = state, np.repeat(state[:, None], n_agents, 1)
    if obs_width:
        o = rng.normal(size=(T, n_agents, obs_width))
    fields = {
        "s": s,
        "o": o,
        "a": rng.uniform(-1, 1, (T, n_agents, act_dim)),
        "r": rng.normal(size=(T, 1)),
        "d": np.zeros((T, 1)),
    }
    fields["d"][[9, 29]] = 1
    with h5py.File(path, "w") as f:
        for k, v in fields.items():
            if k != drop:
                f[k] = v
    return fields, state
