"""What b3c_coda.py and omiga_coda.py promise alike: the pieces both files carry are the same code (main() but
for its run name), a diverging run stops with one message, and published OMIGA files train. (test_records.py: a run
stopped
anywhere and resumed gives the same record as one that was never stopped.)"""

import csv
import inspect
import json
import os

import numpy as np
import pytest
import torch

from conftest import run_warm, write_omiga

import b3c_coda
import data
import envs
import messages
import omiga_coda
import record

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("name", ["Communication", "soft_update", "evaluate", "main"])
def test_pieces_in_both_files_are_the_same_code(name):
    b3c, omiga = (inspect.getsource(getattr(module, name)) for module in (b3c_coda, omiga_coda))
    assert b3c == omiga


@pytest.mark.parametrize("module", [b3c_coda, omiga_coda], ids=["b3c", "omiga"])
@pytest.mark.parametrize("comm", [True, False], ids=["comm", "no-comm"])
def test_500_iterations_on_expert_data_learn_to_run(expert_hck1, module, comm):
    """From an untrained actor, whose cheetah barely moves (a return near 0), 500 iterations on 4 expert episodes
    bring the deterministic return far above it, with and without communication: the algorithm learns."""
    torch.manual_seed(0)
    args = module.Args(task="hc-k1", dataset=expert_hck1, comm=comm, hidden=64)
    buffer = data.ReplayBuffer(data.load("hc-k1", expert_hck1), seed=0)
    learner, _ = module.make_learner(args, 6, 4, 1, 17, torch.device("cpu"), buffer)
    untrained, _, _ = module.evaluate(learner.actor, "hc-k1", 2, 0, torch.device("cpu"))
    for _ in range(500):
        learner.update(buffer.sample(128))
    trained, _, _ = module.evaluate(learner.actor, "hc-k1", 2, 0, torch.device("cpu"))
    assert trained > untrained + 0.25 * buffer.return_mean, (untrained, trained, buffer.return_mean)  # 0.25 x 3400


def diverging_run(dataset):
    return [
        "--task",
        "hc-k1",
        "--dataset",
        dataset,
        "--learning-rate",
        "1e6",
        "--iterations",
        "100",
        "--log-every",
        "10",
        "--eval-every",
        "10",
        "--eval-episodes",
        "1",
        "--hidden",
        "32",
        "--run-name",
        "d",
        "--threads",
        "1",
    ]


def short_run(dataset, *extra):
    return [
        "--task",
        "hc",
        "--dataset",
        dataset,
        "--iterations",
        "20",
        "--log-every",
        "10",
        "--eval-every",
        "20",
        "--eval-episodes",
        "1",
        "--hidden",
        "32",
        "--threads",
        "1",
        *extra,
    ]


@pytest.mark.parametrize("script", ["b3c_coda.py", "omiga_coda.py"])
def test_divergence_stops_clearly_and_published_files_train(tiny_hck1, tmp_path, script):
    """A diverging run stops with one message and saves nothing. A file as OMIGA publishes it (s and o both
    per-agent z-scored, (T, 6, 23)) trains from the command line, and evaluation feeds the policies the same
    convention; omiga_coda.py also trains on an OG-MARL Vault (`--dataset <name>.vlt/<uid>`) as flashbax writes one."""
    from test_data import published_vault

    path = str(tmp_path / "HalfCheetah-v2-6x1-expert.hdf5")
    fields, _ = write_omiga(path, T=300)
    jobs = [[diverging_run(tiny_hck1), None], [short_run(path, "--run-name", "p"), None]]
    if script == "omiga_coda.py":
        vault = str(tmp_path / "hc_expert.vlt" / "20240101")
        published_vault(vault, "hc", T=300)  # in OG-MARL's published layout
        jobs.append([short_run(vault), None])
    diverged, published, *from_vault = run_warm(script, jobs, tmp_path)

    code, _, err = diverged
    assert code != 0 and "Traceback" not in err
    assert "training diverged at iteration 10:" in err and "not finite" in err
    assert (
        not (tmp_path / "runs" / "d" / "model.pt").exists() and not (tmp_path / "runs" / "d" / "checkpoint.pt").exists()
    )

    code, out, err = published
    assert code == 0 and "eval return" in out, err
    assert torch.load(tmp_path / "runs" / "p" / "model.pt", weights_only=True)["obs_convention"] == "omiga"
    # the mixer sees what the official code's sees: agent 0's vector (B3C) or all six side by side (OMIGA), 23 each
    learner = torch.load(tmp_path / "runs" / "p" / "checkpoint.pt", weights_only=True)["learner"]
    mixer_in = (
        learner["critic"]["hyper_b1.weight"].shape[1]
        if script == "b3c_coda.py"
        else learner["mixer"]["body.0.weight"].shape[1]
    )
    assert mixer_in == (23 if script == "b3c_coda.py" else 6 * 23)
    in_effect = json.load(open(tmp_path / "runs" / "p" / "run.json"))["in_effect"]
    assert in_effect["mixer_input"].startswith("agent 0's" if script == "b3c_coda.py" else "every agent's")

    for code, out, err in from_vault:
        assert code == 0 and "eval return" in out, err
        assert (tmp_path / "runs" / "omiga_coda__hc__20240101__0" / "model.pt").exists()


def test_divergence_message_names_the_last_good_checkpoint():
    network = torch.nn.Linear(2, 2)
    record.stop_if_diverged({"critic_loss": 1.0}, [network], 30, "runs/r/checkpoint.pt", 20)  # all finite: goes on
    with pytest.raises(
        SystemExit,
        match=r"iteration 30: critic_loss not finite; the last good checkpoint is "
        r"runs/r/checkpoint.pt \(iteration 20\)",
    ):
        record.stop_if_diverged(
            {"critic_loss": float("nan"), "bc_loss": 0.1}, [network], 30, "runs/r/checkpoint.pt", 20
        )
    with torch.no_grad():
        network.weight[0, 0] = float("inf")  # the last step of a window can break the weights before any loss shows it
    with pytest.raises(SystemExit, match="the weights not finite"):
        record.stop_if_diverged({"critic_loss": 1.0}, [network], 30, "runs/r/checkpoint.pt", 20)


@pytest.mark.parametrize("task", ["hc-k1", "hop", "sw-k0", "pp-0.5"])
def test_capture_video_frames_make_an_mp4_that_reads_back(task, tmp_path):
    """Every task family renders (MuJoCo's offscreen renderer, or predator-prey drawn) frames that change as the
    agents move, and write_video makes of them an mp4 that reads back frame by frame."""
    import imageio.v2 as imageio

    import envs

    env = envs.make(task, 1, seed=0, render=True)
    env.reset()
    frames, rng = [env.render()], np.random.default_rng(0)
    for _ in range(12):
        env.step(rng.uniform(-1, 1, (1, env.n_agents, env.act_dim)))
        frames.append(env.render())
    path = str(tmp_path / "videos" / "episode.mp4")
    record.write_video(path, frames, task)
    written = [frame for frame in imageio.get_reader(path)]  # (list() asks the reader for a length it lacks)
    assert len(written) == len(frames) and written[0].shape == frames[0].shape == (*frames[0].shape[:2], 3)
    assert len({frame.tobytes() for frame in written}) > len(written) // 2  # the frames differ from one another


@pytest.mark.parametrize("module", [b3c_coda, omiga_coda], ids=["b3c", "omiga"])
def test_evaluation_gives_the_discounted_return_to_go(module, monkeypatch):
    """evaluate()'s third value, logged beside the critic's Q: the mean over every step of G_t = sum_k gamma^k
    r_{t+k}, written out here from the rewards the environment gave."""
    make, rewards = envs.make, []

    def recording(*args, **kwargs):
        env = make(*args, **kwargs)
        step = env.step

        def recorded_step(action):
            result = step(action)
            rewards.append(result[2].copy())
            return result

        env.step = recorded_step
        return env

    monkeypatch.setattr(envs, "make", recording)
    torch.manual_seed(0)
    mean, _, discounted = module.evaluate(module.Actor(6, 4, 1, 16, comm=True), "hc-k1", 2, 0, torch.device("cpu"),
                                          gamma=0.9)
    r = np.array(rewards, dtype=np.float64)  # (1000, 2): no hc episode ends before its time limit
    returns_to_go = [sum(0.9**k * r[t + k] for k in range(min(len(r) - t, 300))) for t in range(len(r))]
    assert mean == pytest.approx(r.sum(0).mean()) and discounted == pytest.approx(np.mean(returns_to_go), rel=1e-6)


def test_evaluation_records_the_first_episode_only():
    """Predator-prey episodes are 50 steps: the first frame and one after each of its 49 steps before the last,
    after which the environment restarts (its frames would belong to another episode)."""
    torch.manual_seed(0)
    actor = b3c_coda.Actor(3, 16, 2, 16, comm=True)
    frames = []
    b3c_coda.evaluate(actor, "pp-0.5", 3, 0, torch.device("cpu"), frames=frames)
    assert len(frames) == 50


GOLDEN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "golden")


@pytest.mark.parametrize("script", ["b3c_coda.py", "omiga_coda.py"])
@pytest.mark.parametrize("comm", ["--comm", "--no-comm"])
def test_default_runs_are_unchanged_by_the_control(script, comm, tmp_path):
    """A default run's metrics.csv (the time columns left out) equals the one the code wrote before --self-only
    existed (tests/golden/, written at commit 70316de on a random predator-prey dataset): byte for byte on the
    CPU that wrote it, to float32 rounding on another CPU, whose kernels may round otherwise."""
    dataset = str(tmp_path / "pp-random.npz")
    data.save(data.random_dataset("pp-0.5", 20, 50, seed=0), dataset)
    argv = ["--task", "pp-0.5", "--dataset", dataset, comm, "--iterations", "30", "--log-every", "10",
            "--eval-every", "30", "--eval-episodes", "4", "--threads", "1", "--run-name", "default"]
    ((code, _, err),) = run_warm(script, [[argv, None]], tmp_path)
    assert code == 0, err
    with open(tmp_path / "runs" / "default" / "metrics.csv") as f:
        rows = [{k: v for k, v in row.items() if k not in ("seconds", "iterations_per_second")}
                for row in csv.DictReader(f)]
    assert all((row["eval_discounted_return"] != "") == (row["eval_return_mean"] != "") for row in rows)
    with open(os.path.join(GOLDEN, f"{script.removesuffix('.py')}_{comm.removeprefix('--')}.csv")) as f:
        before = list(csv.DictReader(f))
    rows = [{k: v for k, v in row.items() if k != "eval_discounted_return"} for row in rows]  # a later column
    with open(os.path.join(GOLDEN, "machine.json")) as f:
        golden_machine = json.load(f)
    here = record.machine_and_code()
    if (here["cpu"], here["vector_extensions"]) == (golden_machine["cpu"], golden_machine["vector_extensions"]):
        assert rows == before
    else:
        assert [row.keys() for row in rows] == [row.keys() for row in before]
        for row, old in zip(rows, before):
            for key in row:
                assert (row[key] == old[key] == "") or float(row[key]) == pytest.approx(float(old[key]), rel=1e-4), key


@pytest.mark.parametrize("module", [b3c_coda, omiga_coda], ids=["b3c", "omiga"])
def test_the_control_hears_no_other_agent(module):
    """--self-only: agent 2's action does not move when the other agents' observations do (with CODA it does),
    messages.attend (Eq. 5 written out, what the ablations use) gives the control's output, and its runs are named
    apart. The control without the CODA actor is refused."""
    torch.manual_seed(0)
    obs = torch.randn(5, 4, 3)
    moved = obs.clone()
    moved[:, [0, 1, 3]] += torch.randn(5, 3, 3)
    for self_only in (False, True):
        actor = module.Actor(4, 3, 2, 32, comm=True, self_only=self_only)
        change = (actor.act(obs)[:, 2] - actor.act(moved)[:, 2]).abs().max().item()
        assert (change == 0) == self_only, change
        e = actor.encoder(torch.cat([obs, actor.agent_ids.expand(5, -1, -1)], -1))
        written_out, weights = messages.attend(actor.comm, *messages.own_messages(actor.comm, e))
        torch.testing.assert_close(written_out, actor.comm(e))
        assert torch.equal(weights == 1, torch.eye(4, dtype=torch.bool).expand(5, -1, -1)) == self_only
    args = module.Args(task="hc-k1", dataset="e-m2", self_only=True, seed=2)
    prefix = module.SCRIPT.removesuffix("_coda.py")
    assert record.default_run_name(module.SCRIPT, args) == f"{prefix}_coda_self__hc-k1__e-m2__2"
    with pytest.raises(SystemExit, match="--self-only --no-comm"):
        record.check_arguments(module.Args(task="hc-k1", dataset="e-m2", self_only=True, comm=False), [])
