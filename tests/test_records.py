"""A run's record cannot be corrupted: a kill between any two writes, a second writer, a resume with other
arguments, bad arguments and files that are not what they claim to be. Both training scripts share this code
(test_shared.py keeps the copies equal), so most checks run on b3c_coda.py and a few on omiga_coda.py."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import b3c_coda
import data
import omiga_coda
import record
import runs
import sweep
from conftest import run_warm
from test_results import write_run

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def losses_and_evaluations(path):
    """metrics.csv without its wall-clock columns."""
    with open(path) as f:
        return [
            {k: v for k, v in row.items() if k not in ("seconds", "iterations_per_second")} for row in csv.DictReader(f)
        ]


def tiny(dataset, *extra):
    """A short predator-prey run: 40 iterations, a row every 10, evaluations at 20 and 40."""
    return [
        "--task",
        "pp-0.5",
        "--dataset",
        dataset,
        "--iterations",
        "40",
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


# (file, its n-th write): each row writes metrics.csv and checkpoint.pt, an evaluation model.pt between them;
# each write of the evaluation at iteration 20 and of the final one at 40, the run then one write short of finished
KILL_POINTS = [
    ("metrics.csv", 2),
    ("model.pt", 1),
    ("checkpoint.pt", 2),
    ("metrics.csv", 4),
    ("model.pt", 2),
    ("checkpoint.pt", 4),
]


@pytest.mark.parametrize(
    "script, kill_points", [("b3c_coda.py", KILL_POINTS), ("omiga_coda.py", [KILL_POINTS[0], KILL_POINTS[4]])]
)
def test_a_kill_after_any_write_then_resume_gives_the_uninterrupted_record(tiny_pp, tmp_path, script, kill_points):
    names = [f"killed_{file}_{count}" for file, count in kill_points]
    killed = run_warm(
        script,
        [[tiny(tiny_pp, "--run-name", "straight"), None]]
        + [[tiny(tiny_pp, "--run-name", name), point] for name, point in zip(names, kill_points)],
        tmp_path,
    )
    assert [code for code, _, _ in killed] == [0] + [137] * len(kill_points)
    # as sweep.py does: --resume where a checkpoint exists, else start again
    resumed = run_warm(
        script,
        [
            [
                tiny(tiny_pp, "--run-name", name)
                + (["--resume"] if (tmp_path / "runs" / name / "checkpoint.pt").exists() else []),
                None,
            ]
            for name in names
        ],
        tmp_path,
    )
    assert [code for code, _, _ in resumed] == [0] * len(kill_points), resumed
    straight = losses_and_evaluations(tmp_path / "runs" / "straight" / "metrics.csv")
    assert [row["iteration"] for row in straight] == ["10", "20", "30", "40"]
    for name in names:
        run_dir = tmp_path / "runs" / name
        assert losses_and_evaluations(run_dir / "metrics.csv") == straight, name
        assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["iteration"] == 40
        assert json.load(open(run_dir / "run.json"))["finished"]  # also where the kill came before it was marked
        assert len(runs.read_metrics(str(run_dir / "metrics.csv"), 40, 20)) == 2
        tensorboard_matches_metrics(run_dir)  # no step twice, none missing, after any kill
    for (file, count), (_, out, _) in zip(kill_points, resumed):
        assert ("is finished: its checkpoint is at iteration 40" in out) == ((file, count) == ("checkpoint.pt", 4))


def tensorboard_matches_metrics(run_dir):
    """The run's TensorBoard events, read back as TensorBoard reads them (purged steps dropped), hold every row of
    metrics.csv once: each loss under losses/ or values/, and each evaluation under eval/."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir)).Reload()
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    tags = {
        name: f"{'losses' if name.endswith('_loss') else 'values'}/{name}"
        for name in rows[0]
        if name
        not in (
            "iteration",
            "seconds",
            "eval_return_mean",
            "eval_return_std",
            "normalized_score",
            "eval_discounted_return",
            "iterations_per_second",
        )
    }
    tags |= {"eval_return_mean": "eval/return", "normalized_score": "eval/normalized_score",
             "eval_discounted_return": "eval/discounted_return"}
    for column, tag in tags.items():
        logged = [(e.step, e.value) for e in events.Scalars(tag)]
        expected = [(int(r["iteration"]), float(r[column])) for r in rows if r[column]]
        assert [s for s, _ in logged] == [s for s, _ in expected], (run_dir, tag)
        assert [v for _, v in logged] == pytest.approx([v for _, v in expected], rel=1e-5, abs=1e-6), (run_dir, tag)
    assert "hyperparameters/text_summary" in events.Tags()["tensors"]
    summary = events.Tensors("hyperparameters/text_summary")[0].tensor_proto.string_val[0].decode()
    in_effect = json.load(open(os.path.join(run_dir, "run.json")))["in_effect"]
    typed = json.load(open(os.path.join(run_dir, "run.json")))["args"]
    assert f"|alpha|{typed['alpha']}|" in summary and f"|in effect: alpha|{in_effect['alpha']}|" in summary


def wandb_records(path):
    """The records of an offline W&B run file: a 7-byte header (":W&B", magic, version), then LevelDB-style
    records in 32 KiB blocks (crc32, length, type: 1 whole, 2-4 first / middle / last piece), each a protobuf."""
    import struct

    from wandb.proto import wandb_internal_pb2

    with open(path, "rb") as f:
        raw = f.read()
    assert raw[:4] == b":W&B"
    block, position, pending, records = 32768, 7, b"", []
    while position + 7 <= len(raw):
        if block - position % block < 7:  # a block's last bytes are padding
            position += block - position % block
            continue
        _, length, kind = struct.unpack("<IHB", raw[position : position + 7])
        if length == 0 and kind == 0:
            break
        pending, position = pending + raw[position + 7 : position + 7 + length], position + 7 + length
        if kind in (1, 4):
            records.append(wandb_internal_pb2.Record.FromString(pending))
            pending = b""
    return records


def test_track_writes_a_wandb_run_with_the_config_and_every_row(tiny_pp, tmp_path, monkeypatch):
    """--track under WANDB_MODE=offline: one W&B run named as the run folder, every argument in its config, and
    every row of metrics.csv in its history at its iteration. (--capture-video too: the final evaluation's mp4.)"""
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    tracked = tiny(tiny_pp, "--run-name", "w", "--track", "--capture-video")
    ((code, _, err),) = run_warm("b3c_coda.py", [[tracked, None]], tmp_path)
    assert code == 0, err
    run_dir = tmp_path / "runs" / "w"
    assert (run_dir / "videos" / "iteration_40.mp4").stat().st_size > 0  # the 50 frames of the first episode
    (path,) = run_dir.glob("wandb/offline-run-*/run-*.wandb")
    assert path.name == f"run-{open(run_dir / 'wandb_id').read().strip()}.wandb"  # the id --resume continues
    records = wandb_records(path)
    (run,) = [r.run for r in records if r.WhichOneof("record_type") == "run"]
    config = {item.key: json.loads(item.value_json) for item in run.config.update}
    assert run.display_name == "w" and run.project == "coda" and config["task"] == "pp-0.5" and config["track"]
    history = [
        {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in r.history.item}
        for r in records
        if r.WhichOneof("record_type") == "history"
    ]
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [h["_step"] for h in history] == [int(r["iteration"]) for r in rows]
    for h, r in zip(history, rows):
        assert h["losses/critic_loss"] == pytest.approx(float(r["critic_loss"]), rel=1e-6)
        assert ("eval/return" in h) == bool(r["eval_return_mean"])


def train(*args, cwd, script="b3c_coda.py", **kw):
    return subprocess.Popen(
        [sys.executable, os.path.join(ROOT, script), *args, "--threads", "1"],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def holder_pid(lock_path, timeout=120):
    """The PID a run writes into its lock file once it holds the lock."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if os.path.exists(lock_path) and open(lock_path).read().strip():
            return int(open(lock_path).read())
        time.sleep(0.2)
    raise AssertionError(f"no process took {lock_path}")


def test_a_second_process_on_a_running_run_exits_at_once_naming_the_holder(tiny_pp, tmp_path):
    common = ["--task", "pp-0.5", "--dataset", tiny_pp, "--hidden", "32", "--eval-episodes", "1", "--run-name", "r"]
    first = train(*common, "--iterations", "1000000", cwd=tmp_path)
    try:
        pid = holder_pid(tmp_path / "runs" / "r" / "run.lock")
        assert pid == first.pid
        for extra in ([], ["--resume"]):
            second = train(*common, "--iterations", "1000000", *extra, cwd=tmp_path)
            out, err = second.communicate(timeout=120)
            assert second.returncode != 0 and "Traceback" not in err
            assert f"runs/r is in use by process {first.pid}" in err and "dataset" not in out
    finally:
        first.kill()
        first.wait()


def process_alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


@pytest.mark.skipif(sys.platform != "linux", reason="PR_SET_PDEATHSIG is Linux's")
def test_a_sigkilled_sweep_leaves_no_training_process(tiny_pp, tmp_path):
    command = [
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
        "1000000",
        "--eval-every",
        "500000",
        "--workdir",
        str(tmp_path),
        "--results-dir",
        str(tmp_path / "results"),
    ]
    parent = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        pid = holder_pid(tmp_path / "runs" / "b3c__pp-0.5__pp-tiny.npz__0" / "run.lock")
        assert process_alive(pid)
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    deadline = time.time() + 10
    while process_alive(pid) and time.time() < deadline:
        time.sleep(0.1)
    assert not process_alive(pid)


def test_a_changed_argument_on_resume_is_refused_and_iterations_may_grow(tiny_pp, tmp_path):
    short = tiny(tiny_pp, "--run-name", "r")
    short[short.index("--iterations") + 1] = "20"
    grown = tiny(tiny_pp, "--run-name", "r", "--resume")
    first, refused, again, grew = run_warm(
        "b3c_coda.py",
        [
            [short, None],
            [grown + ["--seed", "1", "--learning-rate", "1e-3"], None],
            [tiny(tiny_pp, "--run-name", "r"), None],
            [grown, None],
        ],
        tmp_path,
    )
    assert first[0] == 0 and grew[0] == 0
    assert refused[0] != 0 and "Traceback" not in refused[2]
    assert "not the same run: --learning-rate 0.001 (the run has 0.0005); --seed 1 (the run has 0)" in refused[2]
    assert again[0] != 0 and "already holds a run" in again[2] and "--resume" in again[2]  # the earlier run is kept
    assert [row["iteration"] for row in losses_and_evaluations(tmp_path / "runs" / "r" / "metrics.csv")] == [
        "10",
        "20",
        "30",
        "40",
    ]


def test_a_run_started_before_the_discounted_return_column_resumes_with_it_empty_in_earlier_rows(tiny_pp, tmp_path):
    short = tiny(tiny_pp, "--run-name", "r")
    short[short.index("--iterations") + 1] = "20"
    assert run_warm("b3c_coda.py", [[short, None]], tmp_path)[0][0] == 0
    path = tmp_path / "runs" / "r" / "metrics.csv"
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    at = rows[0].index("eval_discounted_return")
    with open(path, "w", newline="") as f:  # the metrics.csv of a run parked before the column existed
        csv.writer(f).writerows(row[:at] + row[at + 1:] for row in rows)
    ((code, _, err),) = run_warm("b3c_coda.py", [[tiny(tiny_pp, "--run-name", "r", "--resume"), None]], tmp_path)
    assert code == 0, err
    with open(path, newline="") as f:
        evaluated = {row["iteration"]: row["eval_discounted_return"] for row in csv.DictReader(f)
                     if row["eval_return_mean"]}
    assert evaluated["20"] == "" and np.isfinite(float(evaluated["40"])), evaluated  # 40: evaluated after the resume


def test_a_resume_on_another_rollout_names_what_differs_the_cpus_and_the_way_on(tiny_pp, tmp_path):
    """As if the run had started on another CPU, whose rollout of the dataset had another mean."""
    short = tiny(tiny_pp, "--run-name", "r")
    short[short.index("--iterations") + 1] = "20"
    assert run_warm("b3c_coda.py", [[short, None]], tmp_path)[0][0] == 0
    run_dir = tmp_path / "runs" / "r"
    checkpoint = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    here_mean = checkpoint["dataset"]["return_mean"]
    checkpoint["dataset"]["return_mean"] = here_mean + 1.0
    torch.save(checkpoint, run_dir / "checkpoint.pt")
    run_record = json.loads((run_dir / "run.json").read_text())
    run_record["starts"][-1]["cpu"] = "Another CPU @ 1.00GHz"
    (run_dir / "run.json").write_text(json.dumps(run_record))
    code, _, err = run_warm("b3c_coda.py", [[tiny(tiny_pp, "--run-name", "r", "--resume"), None]], tmp_path)[0]
    assert code != 0 and "Traceback" not in err
    assert f"return_mean {here_mean} (the run's {here_mean + 1.0})" in err
    assert "It trained on Another CPU @ 1.00GHz; this machine is " in err and "delete runs/r" in err
    assert "fingerprint" not in err  # the fingerprint hashes the arrays, which are the same here


def test_model_and_checkpoint_hold_only_plain_data(tiny_pp, tmp_path):
    """What weights_only=True loads: tensors, numbers, strings, lists and dicts; no class of ours."""
    assert run_warm("b3c_coda.py", [[tiny(tiny_pp, "--run-name", "p"), None]], tmp_path)[0][0] == 0
    for name in ("model.pt", "checkpoint.pt"):
        saved = torch.load(tmp_path / "runs" / "p" / name, weights_only=True)
        assert saved["script"] == "b3c_coda.py" and saved["args"]["seed"] == 0
    dataset = torch.load(tmp_path / "runs" / "p" / "checkpoint.pt", weights_only=True)["dataset"]
    assert dataset["fingerprint"] == data.fingerprint(data.load_npz(tiny_pp))
    assert np.isclose(dataset["return_mean"], data.card(data.load_npz(tiny_pp))["return_mean"])


@pytest.mark.parametrize(
    "module, kw, message",
    [
        (b3c_coda, {"batch_size": 0}, "--batch-size 0: must be positive"),
        (b3c_coda, {"learning_rate": 0.0}, "--learning-rate 0.0: must be positive"),
        (b3c_coda, {"iterations": 0}, "--iterations 0: must be positive"),
        (b3c_coda, {"eval_every": 0}, "--eval-every 0: must be positive"),
        (b3c_coda, {"log_every": -1}, "--log-every -1: must be positive"),
        (b3c_coda, {"eval_episodes": -2}, "--eval-episodes -2: must be positive (or 0"),
        (b3c_coda, {"message_dim": 0}, "--message-dim 0: must be at least 1 with communication"),
        (b3c_coda, {"heads": 3}, "--heads 3: must be at least 1 and divide --message-dim 8"),
        (b3c_coda, {"alpha": -1.0}, "--alpha -1.0: must be non-negative"),
        (b3c_coda, {"clip_m": -0.5}, "--clip-m -0.5: must be non-negative"),
        (b3c_coda, {"task": "hop", "dataset": "e-m2"}, "--dataset e-m2 needs the 'm2' behaviour policy of 'hop'"),
        (b3c_coda, {"task": "walker"}, "unknown task 'walker'"),
        (b3c_coda, {"dataset": "expert"}, "unknown dataset 'expert'"),
        (b3c_coda, {"dataset": "missing.npz"}, "--dataset missing.npz: no such file"),
        (omiga_coda, {"alpha": 0.0}, "--alpha 0.0: must be positive"),
        (omiga_coda, {"action_eps": 1e-9}, "--action-eps 1e-09: must lie in (0, 1)"),
        (omiga_coda, {"heads": 3}, "--heads 3: must be at least 1 and divide --message-dim 8"),
    ],
)
def test_each_bad_argument_is_named_with_what_is_allowed(module, kw, message):
    def problems(**given):
        args = module.Args(**{"task": "hc-k1", "dataset": "e"} | given)
        try:
            record.check_arguments(args, module.argument_problems(args))
        except SystemExit as stop:
            return [line.removeprefix("error: ") for line in str(stop.code).splitlines()]
        return []

    found = problems(**kw)
    assert len(found) == 1 and found[0].startswith(message), found
    assert problems() == [] and problems(comm=False, message_dim=0) == []


def test_bad_arguments_stop_the_script_before_any_work(tmp_path):
    bad = ["--task", "hop", "--dataset", "e-m2", "--message-dim", "0"]
    ((code, out, err),) = run_warm("b3c_coda.py", [[bad, None]], tmp_path)
    assert code != 0 and "Traceback" not in err and not (tmp_path / "runs").exists()
    assert err.splitlines() == [
        "error: --message-dim 0: must be at least 1 with communication (or use --no-comm)",
        next(line for line in err.splitlines() if line.startswith("error: --dataset e-m2 needs")),
    ]
    assert "building" not in err and out == ""


class CreatesAFile:
    """A pickle that, when loaded with weights_only=False, creates a file: what a crafted model.pt can do."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return open, (self.path, "w")


def test_files_are_data_not_code_and_bad_files_are_named(tiny_pp, tmp_path):
    crafted, victim = tmp_path / "crafted.pt", tmp_path / "created_on_load"
    torch.save({"script": "b3c_coda.py", "actor": CreatesAFile(str(victim))}, crafted)
    damaged, missing = tmp_path / "damaged.pt", tmp_path / "nothing.pt"
    torch.save({"script": "omiga_coda.py", "actor": {"weight": torch.zeros(100, 100)}}, damaged)
    damaged.write_bytes(damaged.read_bytes()[:1000])
    (tmp_path / "runs" / "broken").mkdir(parents=True)
    (tmp_path / "runs" / "broken" / "checkpoint.pt").write_bytes(b"not a zip")
    model = tmp_path / "runs" / "m" / "model.pt"
    trained, resumed, other, pickle, own, cut, missed = run_warm(
        "omiga_coda.py",
        [[tiny(tiny_pp, "--run-name", "m"), None], [tiny(tiny_pp, "--run-name", "broken", "--resume"), None],
         [tiny(tiny_pp, "--run-name", "m", "--resume"), None, "b3c_coda.py"]]
        + [[[str(path), "--eval-episodes", "1"], None, "messages.py"] for path in (crafted, model, damaged, missing)],
        tmp_path,
    )
    assert pickle[0] != 0 and not victim.exists()  # refused without running what it holds
    assert pickle[2].startswith(f"{crafted}: not a readable model.pt") and len(pickle[2].strip().splitlines()) == 1
    assert trained[0] == 0 and own[0] == 0 and "return" in own[1]
    checkpoint = os.path.join("runs", "m", "checkpoint.pt")
    assert other[0] != 0 and other[2].strip() == f"{checkpoint} was trained by omiga_coda.py: use it with omiga_coda.py"
    assert missed[0] != 0 and missed[2].strip() == f"{missing}: no such file"
    assert cut[0] != 0 and cut[2].startswith(f"{damaged}: not a readable model.pt") and len(cut[2].splitlines()) == 1
    assert resumed[0] != 0 and resumed[2].startswith("runs/broken/checkpoint.pt: not a readable checkpoint.pt")
    assert len(resumed[2].splitlines()) == 1


@pytest.mark.parametrize(
    "rows, message",
    [
        (0, "holds no rows"),
        (50, "has no episode end (no row is terminated or truncated), so no episode return to normalise scores by"),
    ],
)
def test_a_data_file_with_no_rows_or_no_episode_end_is_refused_in_one_line(tmp_path, rows, message):
    part = data.random_dataset("hc-k1", episodes=1, episode_length=60).rows(slice(0, rows))  # no episode ends yet
    path = str(tmp_path / "part.npz")
    data.save(part, path)
    with pytest.raises(ValueError) as error:
        data.load("hc-k1", path)
    assert str(error.value) == f"{path} {message}"


def test_a_damaged_file_of_the_users_own_is_not_called_a_cache(tmp_path):
    path = tmp_path / "mine.npz"
    path.write_bytes(b"PK\x03\x04 not really")
    with pytest.raises(ValueError, match="mine.npz is damaged") as error:
        data.load("hc-k1", str(path))
    assert "rebuild" not in str(error.value) and "cache" not in str(error.value)


@pytest.fixture
def results_record(tmp_path):
    root = tmp_path / "results"
    write_run(root, "b3c__hc-k1__e__0", "hc-k1", "e", 0, [1, 2, 3, 4], False, iterations=40_000, eval_every=10_000)
    return root, root / "b3c__hc-k1__e__0" / "metrics.csv"


def test_the_checked_record_is_read(results_record):
    root, path = results_record
    assert [e[0] for e in runs.read_metrics(str(path), 40_000, 10_000)] == [10_000, 20_000, 30_000, 40_000]
    assert runs.read_runs(str(root))[0].complete


def with_field(lines, number, column, value):
    """Row `number` of a metrics.csv's lines with one column set to value."""
    fields = lines[number].split(",")
    fields[lines[0].split(",").index(column)] = value
    return ",".join(fields)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda lines: lines + [lines[-1]], "row 9 is at iteration 40000, not after the previous row's 40000"),
        (lambda lines: lines[:-1] + [lines[-1][:7]], "cut mid-line"),
        (
            lambda lines: lines[:4] + lines[6:],
            "row 4 evaluates at iteration 30000, where the protocol (--iterations "
            "40000, --eval-every 10000) evaluates at 20000",
        ),
        (
            lambda lines: lines[:2] + [lines[2].replace(",1,", ",,")] + lines[3:],
            "has only some of the evaluation columns",
        ),
        (lambda lines: lines[:2] + [with_field(lines, 2, "eval_return_mean", "nan")] + lines[3:], "eval_return_mean"),
        (lambda lines: lines[:1] + [with_field(lines, 1, "seconds", "inf")] + lines[2:], "row 1 (iteration"),
    ],
)
def test_a_damaged_record_is_refused_naming_the_file_and_row(results_record, damage, message):
    root, path = results_record
    lines = path.read_text().splitlines()
    damaged = damage(lines)
    path.write_text("\n".join(damaged) + ("" if message == "cut mid-line" else "\n"))
    with pytest.raises(ValueError, match=str(path)) as error:
        runs.read_runs(str(root))
    assert message in str(error.value)
    args = sweep.Args(
        algorithms=("b3c",),
        tasks=("hc-k1",),
        datasets=("e",),
        seeds=(0,),
        variants=("no-comm",),
        iterations=40_000,
        eval_every=10_000,
        results_dir=str(root),
        workdir=str(root.parent),
        dry_run=True,
    )
    with pytest.raises(SystemExit, match=message.split("(")[0]):
        sweep.main(args)


def test_results_help_prints_help_and_writes_nothing(tmp_path):
    before = os.stat(os.path.join(ROOT, "RESULTS.md")).st_mtime_ns
    result = subprocess.run(
        [sys.executable, os.path.join(ROOT, "study", "report.py"), "--help"], capture_output=True, text=True,
        timeout=120,
    )
    assert result.returncode == 0 and "usage" in result.stdout.lower() and "--reps" in result.stdout
    assert os.stat(os.path.join(ROOT, "RESULTS.md")).st_mtime_ns == before


@pytest.mark.parametrize("script", ["b3c_coda.py", "omiga_coda.py"])
def test_a_run_that_builds_its_dataset_equals_the_run_that_reads_it_from_the_cache(tmp_path, monkeypatch, script):
    monkeypatch.setenv("CODA_DATA_DIR", str(tmp_path / "cache"))  # empty: the first run rolls the dataset out
    argv = [
        "--task",
        "pp-0.5",
        "--dataset",
        "e",
        "--dataset-episodes",
        "40",
        "--iterations",
        "40",
        "--log-every",
        "10",
        "--eval-every",
        "40",
        "--eval-episodes",
        "1",
        "--hidden",
        "32",
        "--threads",
        "1",
    ]
    jobs = [[argv + ["--run-name", name], None] for name in ("built", "cached")]
    assert [code for code, _, _ in run_warm(script, jobs, tmp_path)] == [0, 0]
    built, cached = (losses_and_evaluations(tmp_path / "runs" / name / "metrics.csv") for name in ("built", "cached"))
    assert built == cached and len(built) == 4
    starts = [json.load(open(tmp_path / "runs" / name / "run.json"))["starts"] for name in ("built", "cached")]
    assert [s[0]["dataset_built"] for s in starts] == [True, False]


def test_a_dataset_path_with_a_slash_names_the_run_and_a_refused_dataset_leaves_no_run_folder(tiny_pp, tmp_path):
    folder = tmp_path / "data"
    folder.mkdir()
    os.symlink(tiny_pp, folder / "pp.npz")
    missing = str(tmp_path / "missing.vlt" / "Expert")
    junk = folder / "junk.npz"
    junk.write_bytes(b"not a zip")  # passes the argument check (it exists), refused when loaded
    (ok, _, err), (refused, _, refused_err) = run_warm("b3c_coda.py", [
        [tiny(str(folder / "pp.npz")), None],
        [["--task", "pp-0.5", "--dataset", str(junk), "--iterations", "1", "--threads", "1"], None]], tmp_path)
    assert ok == 0, err
    assert (tmp_path / "runs" / "b3c_coda__pp-0.5__pp.npz__0" / "run.json").exists()
    assert refused != 0 and "junk.npz" in refused_err and "Traceback" not in refused_err
    assert sorted(os.listdir(tmp_path / "runs")) == ["b3c_coda__pp-0.5__pp.npz__0"]
    assert record.default_run_name("b3c", b3c_coda.Args(dataset=missing + "/", comm=False)) == "b3c__hc-k1__Expert__0"


def test_sigusr2_stops_a_run_after_its_next_checkpoint_and_resume_gives_the_uninterrupted_record(tiny_pp, tmp_path):
    """What Slurm sends ahead of a time limit or a preemption: the run ends right after its next checkpoint with
    exit status record.STOPPED, and --resume continues it to the record of a run never stopped."""
    args = ["--task", "pp-0.5", "--dataset", tiny_pp, "--iterations", "200", "--log-every", "10", "--eval-every",
            "100", "--eval-episodes", "1", "--hidden", "32", "--threads", "1"]
    (straight, _, straight_err), (stopped, out, err) = run_warm(
        "b3c_coda.py",
        [
            [args + ["--run-name", "straight"], None],
            [args + ["--run-name", "stopped"], ["metrics.csv", 1, "SIGUSR2"]],  # once training has begun
        ],
        tmp_path,
    )
    assert straight == 0, straight_err
    assert stopped == record.STOPPED, out + err
    at = torch.load(tmp_path / "runs" / "stopped" / "checkpoint.pt", weights_only=True)["iteration"]
    assert 0 < at < 200 and f"stopped by SIGUSR2 at iteration {at:,}, after its checkpoint" in out
    ((resumed, _, resumed_err),) = run_warm("b3c_coda.py", [[args + ["--run-name", "stopped", "--resume"], None]],
                                            tmp_path)
    assert resumed == 0, resumed_err
    metrics = tmp_path / "runs" / "stopped" / "metrics.csv"
    assert losses_and_evaluations(metrics) == losses_and_evaluations(tmp_path / "runs" / "straight" / "metrics.csv")
