"""Reading the committed run records of results/: one Run per results/<run>/ (run.json, metrics.csv checked row by
row, messages.json, noise_floor.json, probe.json), grouped by case, and the formatting every table shares."""

import csv
import json
import math
import os
from collections import defaultdict
from dataclasses import dataclass, replace

import numpy as np

from suites import FULLY_OBSERVABLE, PAPER_TABLE_1, ROOT


RESULTS = os.path.join(ROOT, "results")


COLUMNS = ("omiga", "b3c", "omiga_coda", "b3c_coda")


LABELS = {"omiga": "OMIGA", "b3c": "B3C", "omiga_coda": "OMIGA+CODA", "b3c_coda": "B3C+CODA",
          "b3c_coda_self": "control (B3C+CODA, self only)", "omiga_coda_self": "control (OMIGA+CODA, self only)"}


PROTOCOL_ITERATIONS = 100_000  # the study's default run length; other lengths are a setting of their own


@dataclass
class Run:
    name: str  # the folder's name, a label only
    record: dict  # run.json
    evaluations: list  # (iteration, return mean, return std, normalised score), checked by read_metrics
    messages: dict  # messages.json ({} if absent)
    probe: dict = None  # probe.json (messages.py --probe; None if absent)
    noise_floor: dict = None  # noise_floor.json: the final actor's own return on evaluation seeds 1-3
    critic: list = None  # B3C's (iteration, q_data, q_policy, evaluation's discounted return or None) of each row

    @property
    def args(self) -> dict:
        return self.record["args"]

    @property
    def in_effect(self) -> dict:
        return self.record["in_effect"]

    @property
    def dataset(self) -> dict:
        return self.record["dataset"]

    @property
    def family(self) -> str:
        """The algorithm: its script's name without .py and _coda (b3c, omiga, or a copy's, e.g. my_b3c)."""
        return self.record["script"].removesuffix(".py").removesuffix("_coda")

    @property
    def column(self) -> str:
        """<family>, <family>_coda or <family>_coda_self (the control, --self-only): whether the actors
        communicate, and whether each attends only to itself."""
        return self.family + ("_coda" if self.args["comm"] else "") + ("_self" if self.args.get("self_only") else "")

    @property
    def case(self) -> tuple:
        """What seeds are pooled over: algorithm family, task, dataset, and any setting off the defaults."""
        return (self.family, self.args["task"], self.args["dataset"], self.setting)

    @property
    def setting(self) -> str:
        """'' for the protocol's settings, else what differs: a given alpha, another observation convention or
        another run length (e.g. 'alpha8.0', 'obs_omiga', 'iterations1000000')."""
        parts = []
        if "alpha_source" in self.in_effect and self.args["alpha"] is not None:  # B3C's alpha: Table 2's unless given
            parts.append(f"alpha{float(self.args['alpha'])}")
        if self.args["obs_convention"] != "raw":
            parts.append(f"obs_{self.args['obs_convention']}")
        if self.args["iterations"] != PROTOCOL_ITERATIONS:
            parts.append(f"iterations{self.args['iterations']}")
        return "__".join(parts)

    @property
    def seed(self) -> int:
        return int(self.args["seed"])

    @property
    def complete(self) -> bool:
        """Every evaluation of the protocol is there (read_metrics has checked where each one falls)."""
        expected = evaluation_iterations(int(self.args["iterations"]), int(self.args["eval_every"]))
        return len(self.evaluations) == len(expected) >= 3

    @property
    def score(self) -> float:
        return float(np.mean([e[1] for e in self.evaluations[-3:]]))

    @property
    def score_se(self) -> float:
        """The standard error of the score from evaluation noise alone: its evaluations' episodes."""
        episodes = self.in_effect.get("eval_episodes") or (100 if self.args["task"].startswith("pp-") else 32)
        last = self.evaluations[-3:]
        return float(np.sqrt(sum(e[2] ** 2 / episodes for e in last)) / len(last))

    @property
    def normalised(self) -> float:
        return self.score / self.dataset["return_mean"]


def evaluation_iterations(iterations: int, eval_every: int) -> list[int]:
    """Where a run of the protocol evaluates: every eval_every iterations, and at its last iteration."""
    return list(range(eval_every, iterations + 1, eval_every)) + ([iterations] if iterations % eval_every else [])


def read_metrics(path: str, iterations: int, eval_every: int) -> list[tuple[int, float, float, float]]:
    """The evaluations (iteration, return mean, return std, normalised score) of a metrics.csv, after checking
    that every row is whole, the iterations strictly increase and the evaluations fall where the protocol puts
    them (a prefix of evaluation_iterations). Raises ValueError naming the file and the row."""
    with open(path, newline="") as f:
        text = f.read()
    if text and not text.endswith("\n"):
        raise ValueError(f"{path}: cut mid-line (row {text.count(chr(10))} has no line end)")
    rows = list(csv.reader(text.splitlines()))
    needed = ("iteration", "eval_return_mean", "eval_return_std", "normalized_score")
    if not rows or any(name not in rows[0] for name in needed):
        raise ValueError(f"{path}: the header lacks one of {needed}")
    header, expected, evaluations, previous = rows[0], evaluation_iterations(iterations, eval_every), [], 0
    column = {name: header.index(name) for name in needed}
    for number, row in enumerate(rows[1:], 1):
        if len(row) != len(header):
            raise ValueError(f"{path}: row {number} has {len(row)} fields, the header {len(header)}")
        try:
            iteration = int(row[column["iteration"]])
            values = [float(row[column[name]]) if row[column[name]] else None for name in needed[1:]]
        except ValueError as error:
            raise ValueError(f"{path}: row {number} is not numbers ({error})") from None
        if iteration <= previous:
            raise ValueError(
                f"{path}: row {number} is at iteration {iteration}, not after the previous row's {previous}"
            )
        previous = iteration
        not_finite = [name for name, field in zip(header, row) if field and not math.isfinite(float(field))]
        if not_finite:  # a NaN evaluation or loss
            raise ValueError(f"{path}: row {number} (iteration {iteration}) holds {', '.join(not_finite)} "
                             f"that is not finite")
        if all(v is None for v in values):
            continue
        if any(v is None for v in values):
            raise ValueError(f"{path}: row {number} (iteration {iteration}) has only some of the evaluation columns")
        if len(evaluations) >= len(expected) or iteration != expected[len(evaluations)]:
            where = f"{expected[len(evaluations)]}" if len(evaluations) < len(expected) else "no further iteration"
            raise ValueError(
                f"{path}: row {number} evaluates at iteration {iteration}, where the protocol "
                f"(--iterations {iterations}, --eval-every {eval_every}) evaluates at {where}"
            )
        evaluations.append((iteration, *values))
    return evaluations


def read_critic_values(path: str) -> list | None:
    """B3C's logged Q values (q_data, q_policy) of every row of a metrics.csv that read_metrics has checked, with
    the evaluation's discounted return-to-go where the row has one; None for a learner that logs no Q."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "q_policy" not in rows[0]:
        return None
    return [(int(row["iteration"]), float(row["q_data"]), float(row["q_policy"]),
             float(row["eval_discounted_return"]) if row.get("eval_discounted_return") else None) for row in rows]


def read_run(folder: str) -> Run:
    """A run's record: run.json (what ran, with what), metrics.csv (checked), messages.json (a +CODA run's
    ablations)."""
    path = os.path.join(folder, "run.json")
    try:
        with open(path) as f:
            record = json.load(f)
        args = record["args"]
        evaluations = read_metrics(
            os.path.join(folder, "metrics.csv"), int(args["iterations"]), int(args["eval_every"])
        )
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as error:
        raise ValueError(f"{folder}: not a run record ({type(error).__name__}: {error})") from None
    script = record.get("script")
    if not (isinstance(script, str) and script.endswith(".py") and script == os.path.basename(script)):
        raise ValueError(f"{path}: written by {script!r}, not by a training script (b3c_coda.py, omiga_coda.py or "
                         f"a copy)")
    messages, probe = {}, None
    if os.path.exists(os.path.join(folder, "messages.json")):
        with open(os.path.join(folder, "messages.json")) as f:
            messages = json.load(f)
    if os.path.exists(os.path.join(folder, "probe.json")):
        with open(os.path.join(folder, "probe.json")) as f:
            probe = json.load(f)
    noise_floor = None
    if os.path.exists(os.path.join(folder, "noise_floor.json")):
        with open(os.path.join(folder, "noise_floor.json")) as f:
            noise_floor = json.load(f)
    critic = read_critic_values(os.path.join(folder, "metrics.csv"))
    return Run(os.path.basename(folder), record, evaluations, messages, probe, noise_floor, critic)


def read_runs(root: str = RESULTS) -> list[Run]:
    """Every run record in root (reruns, in root/reruns/, are read apart with read_reruns)."""
    if not os.path.isdir(root):
        return []
    folders = sorted(f for f in os.listdir(root) if os.path.isfile(os.path.join(root, f, "run.json")))
    return [read_run(os.path.join(root, f)) for f in folders]


def read_parked(root: str = RESULTS) -> list[Run]:
    """The unfinished runs parked in root/<run>/in_progress/ (study/sweep.py --park): their evaluations so far."""
    if not os.path.isdir(root):
        return []
    folders = sorted(f for f in os.listdir(root) if os.path.isfile(os.path.join(root, f, "in_progress", "run.json")))
    return [replace(read_run(os.path.join(root, f, "in_progress")), name=f) for f in folders]


def read_reruns(root: str = RESULTS) -> list[Run]:
    """The reruns (study/sweep.py --suite reruns): a committed run's setting and seed trained again to keep its final
    actor for the message ablations. They are not pooled with the seeds of Table 1."""
    return read_runs(os.path.join(root, "reruns"))


def by_case(runs: list[Run]) -> dict:
    """(family, task, dataset, setting) -> column -> complete runs, sorted by seed."""
    table = defaultdict(lambda: defaultdict(list))
    for run in sorted(runs, key=lambda r: (r.case, r.column, r.seed)):
        if run.complete:
            table[run.case][run.column].append(run)
    return table


def row_key(task: str, dataset: str) -> tuple:
    """Order rows as the paper's Table 1: full observability, then partial MuJoCo, then predator-prey."""
    order = [key for key in PAPER_TABLE_1]
    return (order.index((task, dataset)) if (task, dataset) in order else len(order), task, dataset)


def fmt(values: list[float], digits=1) -> str:
    """mean +- sample std (ddof 1) over seeds (their number); one seed has no std."""
    if not values:
        return ""
    if len(values) == 1:
        return f"{values[0]:.{digits}f} (1)"
    return f"{np.mean(values):.{digits}f} +- {np.std(values, ddof=1):.{digits}f} ({len(values)})"


def protocol_rows(table: dict) -> dict:
    """(task, dataset) -> column -> complete runs at the protocol's settings, every case of Table 1 included."""
    rows = {key: {} for key in PAPER_TABLE_1}
    for family, task, dataset, setting in table:
        if setting == "":
            rows.setdefault((task, dataset), {}).update(table[(family, task, dataset, "")])
    return dict(sorted(rows.items(), key=lambda kv: row_key(*kv[0])))


def group_cases(table: dict, family: str, observability: str) -> list:
    return [
        c
        for c in sorted(table)
        if c[0] == family and c[3] == "" and ((c[1] in FULLY_OBSERVABLE) == (observability == "full"))
    ]


def cases_run(table: dict, family: str, observability: str) -> list:
    """The group's cases where both variants have a complete run."""
    return [
        c for c in group_cases(table, family, observability) if table[c].get(family) and table[c].get(f"{family}_coda")
    ]


def same_rollout(a: Run, b: Run) -> bool:
    """Whether two runs trained on the same rollout of a dataset: by the dataset's fingerprint (data.py) where both
    records have one, else by the mean return to one decimal (older records have no fingerprint)."""
    if a.dataset.get("fingerprint") and b.dataset.get("fingerprint"):
        return a.dataset["fingerprint"] == b.dataset["fingerprint"]
    return round(a.dataset["return_mean"], 1) == round(b.dataset["return_mean"], 1)


def dataset_mean_of(runs: list, key: str) -> float:
    """A dataset statistic averaged over the runs (runs made on different CPUs saw different rollouts)."""
    return float(np.mean([r.dataset[key] for r in runs]))
