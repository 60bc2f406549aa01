"""Behaviour of sweep.py: the grids, skipping and resuming, collecting records into results/, failures that
do not stop the rest, and the submitit path."""

import json
import os
import subprocess
import sys

import pytest
import torch

from conftest import run_warm

import runs
import suites
import sweep

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def train(spec: suites.Spec, iterations: int, eval_every: int, cwd):
    """The run's training command as the sweep gives it, in a warm child (conftest.run_warm)."""
    _, script, *argv = spec.command(iterations, eval_every, eval_episodes=2)
    ((code, _, err),) = run_warm(os.path.basename(script), [[argv, None]], cwd)
    assert code == 0, err


def test_every_suite_compares_like_with_like():
    """Every run name is unique, and every case of every suite runs both variants on the same seeds."""
    # a rerun pairs with the committed runs (the next test); a control or a one-variant study, with committed runs
    with_committed = {"reruns", "b3c-control", "control-1e6", "b3c-full-control", "b3c-own-alpha",
                      "full-1e6-seed1"}
    for name in set(suites.SUITES) - with_committed:
        specs = suites.suite(name)
        assert len({s.name for s in specs}) == len(specs), name
        variants = {}
        for s in specs:
            variants.setdefault((s.algorithm, s.task, s.dataset, s.alpha, s.obs_convention, s.iterations), set()).add(
                (s.comm, s.seed)
            )
        for case, ran in variants.items():
            seeds = {seed for _, seed in ran}
            assert ran == {(comm, seed) for comm in (True, False) for seed in seeds}, (name, case)
    names = {s.name for s in suites.suite("tier1") + suites.suite("tier2") + suites.suite("tier3")}
    assert "b3c__hc-k1__m2__0__alpha8.0" in names and "b3c__hc-k1__m2__0" in names  # Table 2's alpha: no suffix
    pp = next(s for s in suites.suite("tier2") if s.task == "pp-0.5")
    assert "--time-limits-terminal" in pp.command(100, 10)  # the paper's convention on predator-prey
    control = suites.suite("b3c-control")
    assert {(s.task, s.dataset) for s in control} == set(suites.CONTROL_CASES)
    assert {s.seed for s in control if s.self_only} == {0, 1, 2} and all(s.comm for s in control if s.self_only)
    assert control[0].name == "b3c_coda_self__hc-k1__e__0" and "--self-only" in control[0].command(100, 10)
    partners = {f"{v}__{t}__{d}__0__rerun" for v in ("b3c", "b3c_coda") for t, d in suites.CONTROL_CASES}
    partners = partners - {"b3c_coda__sw-k0__e-m2__0__rerun"} | {"b3c_coda__sw-k0__e-m2__0__rerun2"}  # former axes
    assert {s.name for s in control if s.rerun and s.seed == 0} == partners  # seed 0: a same-rollout triple
    swimmer = {f"{v}__sw-k0__e-m2__{seed}__rerun" for v in ("b3c", "b3c_coda") for seed in (1, 2)}  # former axes
    assert {s.name for s in control if s.rerun and s.seed > 0} == swimmer
    assert {s.record("results") for s in control if s.rerun} == {f"results/reruns/{n}" for n in partners | swimmer}
    with pytest.raises(ValueError, match="unknown suite 'tier9'"):
        suites.suite("tier9")
    import b3c_coda

    for (task, dataset), alpha in suites.TIER_3_TABLE_2_ALPHA.items():  # the copy results.py reads without torch
        assert b3c_coda.paper_alpha_m(task, dataset)[0] == alpha


def test_reruns_repeat_committed_coda_runs_and_are_recorded_apart(tmp_path):
    committed = {s.name: s for name in ("tier1", "tier2", "tier3") for s in suites.suite(name)}
    committed["omiga_coda__hc-k1__e__0"] = suites.Spec("omiga", True, "hc-k1", "e", 0)
    reruns = suites.suite("reruns")
    assert len({s.name for s in reruns}) == len(reruns) == 10
    for spec in reruns:
        original = committed[spec.name.removesuffix("__rerun")]
        assert spec.comm and spec.seed == 0  # the same command but for the run's name
        assert [a.removesuffix("__rerun") for a in spec.command(1, 1)] == original.command(1, 1)
        assert spec.record(str(tmp_path)) == str(tmp_path / "reruns" / spec.name)
        assert original.record(str(tmp_path)) == str(tmp_path / original.name)


def test_the_study_suites_cover_the_cases_the_paper_claims_about():
    full = {case for case in runs.PAPER_TABLE_1 if case[0] in runs.FULLY_OBSERVABLE}
    partial = {case for case in runs.PAPER_TABLE_1 if case[0] not in runs.FULLY_OBSERVABLE + ("pp-0.5",)}
    omiga = {(s.task, s.dataset) for s in suites.suite("omiga-full") + suites.suite("tier2") if s.algorithm == "omiga"}
    assert omiga == full  # with tier 2's hop mr, every fully observable case of Table 1
    seeds = {}
    for s in suites.suite("omiga-full") + suites.suite("omiga-full-seeds") + suites.suite("tier2"):
        if s.algorithm == "omiga":
            seeds.setdefault((s.task, s.dataset), set()).add(s.seed)
    assert seeds == {case: {0, 1, 2} for case in full}  # the paper's three seeds on every case of the OMIGA claims
    b3c = {
        (s.task, s.dataset)
        for name in ("tier1", "tier2", "tier3", "b3c-partial")
        for s in suites.suite(name)
        if s.algorithm == "b3c" and s.task not in runs.FULLY_OBSERVABLE + ("pp-0.5",)
    }
    assert b3c == partial  # every partially observable MuJoCo case of Table 1
    # every cell of Table 1, at the protocol's settings: both algorithms, both variants, the paper's three seeds
    cells = {
        (s.algorithm, s.comm, s.task, s.dataset, s.seed)
        for name in suites.SUITES
        for s in suites.suite(name)
        if not s.rerun and s.alpha is None and s.obs_convention == "raw" and s.iterations is None
    }
    assert cells == {
        (a, comm, t, d, seed)
        for t, d in runs.PAPER_TABLE_1
        for a in ("b3c", "omiga")
        for comm in (True, False)
        for seed in (0, 1, 2)
    }
    long = suites.suite("headline-1e6")
    assert [s.name for s in long] == [
        "b3c_coda__hc-k1__e-m2__0__iterations1000000",
        "b3c__hc-k1__e-m2__0__iterations1000000",
        "b3c_coda__hc-k1__e-m2__0__iterations1000000__rerun",
    ]
    assert "1000000" in long[0].command(100_000, 10_000) and "50000" in long[0].command(100_000, 10_000)


def sweep_args(tmp_path, dataset, task="hc-k1", **kw):
    return sweep.Args(
        algorithms=("b3c",),
        tasks=(task,),
        datasets=(dataset,),
        seeds=(0,),
        iterations=40,
        eval_every=20,
        eval_episodes=2,
        workers=2,
        results_dir=str(tmp_path / "results"),
        workdir=str(tmp_path),
        **kw,
    )


def test_local_sweep_collects_skips_and_resumes(tiny_pp, tmp_path, capsys):
    # an unfinished run with a checkpoint at 20 iterations: the sweep resumes it
    spec = suites.Spec("b3c", False, "pp-0.5", tiny_pp, 0)
    train(spec, 20, 20, tmp_path)
    assert sweep.main(sweep_args(tmp_path, tiny_pp, task="pp-0.5")) == 0
    out = capsys.readouterr().out
    assert "0/2 runs done" in out and "b3c_coda__pp-0.5__pp-tiny.npz__0: score" in out and "[2/2" in out
    assert "resumed" in open(tmp_path / "logs" / f"{spec.name}.log").read()
    for name in ("b3c_coda__pp-0.5__pp-tiny.npz__0", "b3c__pp-0.5__pp-tiny.npz__0"):
        folder = tmp_path / "results" / name
        assert sorted(os.listdir(folder)) == sorted(
            ["actor.pt", "args.md", "dataset.json", "metrics.csv", "run.json"]
            + (["messages.json", "noise_floor.json"] if "coda" in name else [])
        )
    coda = tmp_path / "results" / "b3c_coda__pp-0.5__pp-tiny.npz__0"
    messages = json.load(open(coda / "messages.json"))
    assert set(messages) == {"actor", "episodes", *sweep.ABLATIONS} and messages["episodes"] == 2
    assert json.load(open(coda / "run.json"))["finished"]
    actor = torch.load(coda / "actor.pt", weights_only=True)["actor"]
    assert all(v.dtype == torch.float32 for v in actor.values() if v.is_floating_point())
    final = json.load(open(coda / "run.json"))["final_evaluation"]["eval_return_mean"]
    assert messages["own"][0] == pytest.approx(final, abs=1e-9)  # the committed actor is the one evaluated
    floor = json.load(open(coda / "noise_floor.json"))
    assert floor["seeds"] == [1, 2, 3] and len(floor["own"]) == 3  # its own return on other evaluation episodes
    assert sweep.main(sweep_args(tmp_path, tiny_pp, task="pp-0.5")) == 0  # everything done: nothing runs again
    assert "2/2 runs done; 0 to run" in capsys.readouterr().out


def test_a_failed_run_is_reported_and_the_rest_go_on(tiny_pp, tmp_path, capsys):
    args = sweep_args(tmp_path, tiny_pp, task="pp-0.5", variants=("no-comm",))
    args.datasets = (tiny_pp, "expert")
    assert sweep.main(args) == 1
    out = capsys.readouterr().out
    assert "b3c__pp-0.5__expert__0: FAILED" in out and "unknown dataset 'expert'" in out
    assert "b3c__pp-0.5__pp-tiny.npz__0: score" in out and "1 finished, 1 failed" in out


def test_submitit_local_executor_runs_the_same_grid(tiny_pp, tmp_path):
    """The path a Slurm launch takes (a submitit job array), on submitit's local executor, started outside the
    repository root; in its own process, since submitit's logging holds on to the streams it was imported with."""
    pytest.importorskip("submitit")
    result = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "study", "sweep.py"),
            "--tasks",
            "pp-0.5",
            "--datasets",
            tiny_pp,
            "--variants",
            "no-comm",
            "--seeds",
            "0",
            "--iterations",
            "40",
            "--eval-every",
            "20",
            "--eval-episodes",
            "1",
            "--launcher",
            "submitit-local",
            "--workdir",
            str(tmp_path),
            "--results-dir",
            str(tmp_path / "results"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,  # outside the repository root, where a cluster user may well start it
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "b3c__pp-0.5__pp-tiny.npz__0: score" in result.stdout and "submitted 1 jobs, ids " in result.stdout
    assert (tmp_path / "results" / "b3c__pp-0.5__pp-tiny.npz__0" / "metrics.csv").exists()


def test_dry_run_lists_states(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "study", "sweep.py"),
            "--suite",
            "tier2",
            "--dry-run",
            "--workdir",
            str(tmp_path),
            "--results-dir",
            str(tmp_path / "results"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0 and "todo  omiga_coda__hop__mr__2" in result.stdout and "0/24 done" in result.stdout


def test_a_run_stopped_before_its_first_evaluation_is_partial_or_parked_not_todo(tmp_path):
    """A 1e6 run evaluates every 5e4: stopped at 3e4, it has trained, and its state says how far."""
    spec = suites.Spec("b3c", False, "hc-k1", "e-m2", 0, iterations=1000)
    header = "iteration,critic_loss,eval_return_mean,eval_return_std,normalized_score"
    for folder in (tmp_path / "runs" / spec.name, tmp_path / "results" / spec.name / "in_progress"):
        folder.mkdir(parents=True)
        (folder / "run.json").write_text(json.dumps({"args": {"iterations": 1000, "eval_every": 500},
                                                     "starts": [{"cpu": "AMD EPYC"}]}))
        (folder / "metrics.csv").write_text(f"{header}\n100,2.0,,,\n300,1.5,,,\n")
    assert sweep.status(spec, str(tmp_path), str(tmp_path / "results"), 100) == "partial (300)"
    (tmp_path / "runs" / spec.name / "metrics.csv").unlink()
    assert sweep.status(spec, str(tmp_path), str(tmp_path / "results"), 100) == "parked (300 on AMD EPYC)"
    (tmp_path / "results" / spec.name / "in_progress" / "metrics.csv").write_text(f"{header}\n")
    assert sweep.status(spec, str(tmp_path), str(tmp_path / "results"), 100) == "todo"


def test_only_picks_runs_of_the_grid_in_its_order_and_names_the_grid_on_a_wrong_name():
    only = ("b3c_coda__hc__e__0__rerun", "b3c_coda__hc-k1__e__0__rerun")
    picked = sweep.specs_of(sweep.Args(suite="reruns", only=only))
    assert [spec.name for spec in picked] == ["b3c_coda__hc__e__0__rerun", "b3c_coda__hc-k1__e__0__rerun"]
    assert all(spec.rerun for spec in picked)
    with pytest.raises(SystemExit, match="--only: b3c__hc__e__0 not in this grid; its runs: b3c_coda__hc-k1__e-m1"):
        sweep.specs_of(sweep.Args(suite="reruns", only=("b3c__hc__e__0",)))


def test_a_parked_run_resumes_on_a_fresh_workdir(tiny_pp, tmp_path, capsys):
    """--park copies an unfinished run's checkpoint and record to results/<run>/in_progress/; a sweep whose runs/
    folder is gone (another machine) resumes from there and gives the record of a run never stopped."""
    spec = suites.Spec("b3c", False, "pp-0.5", tiny_pp, 0)
    first, second, results_dir = tmp_path / "first", tmp_path / "second", tmp_path / "results"
    first.mkdir()
    train(spec, 20, 20, first)
    grid = dict(
        algorithms=("b3c",),
        tasks=("pp-0.5",),
        datasets=(tiny_pp,),
        seeds=(0,),
        variants=("no-comm",),
        iterations=40,
        eval_every=20,
        eval_episodes=2,
        results_dir=str(results_dir),
    )
    assert sweep.main(sweep.Args(**grid, workdir=str(first), park=True)) == 0
    assert "parked 1 runs" in capsys.readouterr().out
    cpu = json.loads((results_dir / spec.name / "in_progress" / "run.json").read_text())["starts"][-1]["cpu"]
    assert sweep.status(spec, str(second), str(results_dir), 40) == f"parked (20 on {cpu})"
    assert sweep.main(sweep.Args(**grid, workdir=str(second))) == 0
    assert "resumed" in (second / "logs" / f"{spec.name}.log").read_text()
    assert not (results_dir / spec.name / "in_progress").exists()
    straight = tmp_path / "straight"
    straight.mkdir()
    train(spec, 40, 20, straight)

    def strip(path):
        return [row.split(",")[:1] + row.split(",")[2:-1] for row in path.read_text().splitlines()]

    assert strip(results_dir / spec.name / "metrics.csv") == strip(straight / "runs" / spec.name / "metrics.csv")


def test_a_smaller_dataset_is_named_apart_and_reaches_the_training_command():
    spec, = sweep.specs_of(sweep.Args(tasks=("hc-k1",), datasets=("e",), variants=("comm",), seeds=(0,),
                                      dataset_episodes=20))
    assert spec.name == "b3c_coda__hc-k1__e__0__episodes20"  # never taken for a run on the 1000-episode dataset
    command = spec.command(100, 50)
    assert command[command.index("--dataset-episodes") + 1] == "20"


def test_a_slurm_time_limit_too_short_for_a_checkpoint_is_refused():
    with pytest.raises(SystemExit, match="--slurm-time 5: the time-out signal would come 180 s after a job starts"):
        sweep.main(sweep.Args(tasks=("hc-k1",), datasets=("e",), launcher="slurm", slurm_time=5))
    with pytest.raises(SystemExit, match="--slurm-signal-delay 10: a run needs at least 30 s"):
        sweep.main(sweep.Args(tasks=("hc-k1",), datasets=("e",), launcher="slurm", slurm_signal_delay=10))


def test_the_stop_exit_code_is_the_one_the_training_scripts_use():
    """A run stopped by SIGUSR2 after its checkpoint exits with record.STOPPED, which the Slurm job reads as
    "requeue me", not as a failure."""
    import record

    assert sweep.STOPPED == record.STOPPED
