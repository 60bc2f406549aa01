"""The reproduction report: RESULTS.md and results/figures/*.png, generated from results/ alone.

    python results.py                       # after sweep.py has copied finished runs to results/

Every run folder results/<run>/ holds what the training script wrote: args.md, metrics.csv and
dataset.json, and for a +CODA run messages.json (sweep.py: the score with shuffled and mean messages).
A run's score is the mean evaluation return of its last three evaluations; a run counts once it has
reached its --iterations. Aggregates over tasks use rliable (Agarwal et al. 2021): interquartile mean
(IQM) and mean of normalised scores with 95 % stratified-bootstrap intervals, and the probability of
improvement. The same results/ give the same bytes.
"""

import json
import logging
import os
from collections import Counter, defaultdict
from dataclasses import dataclass, replace

import numpy as np

import sweep
from sweep import FULLY_OBSERVABLE, PAPER_TABLE_1, evaluation_iterations, read_metrics

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
COLUMNS = ("omiga", "b3c", "omiga_coda", "b3c_coda")
LABELS = {"omiga": "OMIGA", "b3c": "B3C", "omiga_coda": "OMIGA+CODA", "b3c_coda": "B3C+CODA"}
PROTOCOL_ITERATIONS = 100_000  # the study's default run length; other lengths are a setting of their own


@dataclass
class Run:
    name: str  # the folder's name, a label only
    record: dict  # run.json
    evaluations: list  # (iteration, return mean, return std, normalised score), checked by read_metrics
    messages: dict  # messages.json ({} if absent)
    probe: dict = None  # probe.json (messages.py --probe; None if absent)
    noise_floor: dict = None  # noise_floor.json: the final actor's own return on evaluation seeds 1-3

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
    def column(self) -> str:
        """omiga, b3c, omiga_coda or b3c_coda: the script and whether the actors communicate."""
        return self.record["script"].split("_")[0] + ("_coda" if self.args["comm"] else "")

    @property
    def case(self) -> tuple:
        """What seeds are pooled over: algorithm family, task, dataset, and any setting off the defaults."""
        return (self.column.split("_")[0], self.args["task"], self.args["dataset"], self.setting)

    @property
    def setting(self) -> str:
        """'' for the protocol's settings, else what differs: a given alpha, another observation convention or
        another run length (e.g. 'alpha8.0', 'obs_omiga', 'iterations1000000')."""
        parts = []
        if self.column.startswith("b3c") and self.args["alpha"] is not None:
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
    if record.get("script") not in ("b3c_coda.py", "omiga_coda.py"):
        raise ValueError(f"{path}: written by {record.get('script')!r}, not b3c_coda.py or omiga_coda.py")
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
    return Run(os.path.basename(folder), record, evaluations, messages, probe, noise_floor)


def read_runs(root: str = RESULTS) -> list[Run]:
    """Every run record in root (reruns, in root/reruns/, are read apart with read_reruns)."""
    if not os.path.isdir(root):
        return []
    folders = sorted(f for f in os.listdir(root) if os.path.isfile(os.path.join(root, f, "run.json")))
    return [read_run(os.path.join(root, f)) for f in folders]


def read_parked(root: str = RESULTS) -> list[Run]:
    """The unfinished runs parked in root/<run>/in_progress/ (sweep.py --park): their evaluations so far."""
    if not os.path.isdir(root):
        return []
    folders = sorted(f for f in os.listdir(root) if os.path.isfile(os.path.join(root, f, "in_progress", "run.json")))
    return [replace(read_run(os.path.join(root, f, "in_progress")), name=f) for f in folders]


def read_reruns(root: str = RESULTS) -> list[Run]:
    """The reruns (sweep.py --suite reruns): a committed run's setting and seed trained again to keep its final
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


# ---------------------------------------------------------------------------------------------------
# tables


def protocol() -> str:
    return """## Protocol

- **Iterations:** 1e5 per run, a tenth of the paper's 1e6.
- **Evaluation:** every 1e4 iterations, 32 episodes (predator-prey 100), deterministic actions, seeds
  apart from every dataset rollout.
- **Score of a run:** the mean evaluation return of its last three evaluations (8e4, 9e4, 1e5).
  Normalised score: the score divided by the dataset's mean episode return (the paper's Fig. 4).
- **Hyperparameters:** the paper's Table 2 alpha and M for both variants (`--no-comm` included), OMIGA
  alpha 10; seeds 0, 1, 2; every other setting at the scripts' defaults.
- **Conventions:** TD targets bootstrap through time limits, except on predator-prey, which runs with
  the paper's convention (`--time-limits-terminal`); fully observable tasks give every agent the raw
  state (`--obs-convention raw`), except where a row says otherwise.
- **Datasets:** our own, rolled out of behaviour policies trained here (docs/datasets.md); the paper's
  values come from its own datasets, so compare normalised scores and the direction of each gain.
- **Dataset rebuilds:** a dataset is rolled out on the machine that trains on it. The rollout is
  bit-identical on one machine, not across CPUs with other kernels (an Intel Xeon's against an AMD
  EPYC's: a rounding difference in the policy's forward pass grows through the dynamics), so runs made
  on two machines can see two samples of the same behaviour policies. Each run's `run.json` records its
  dataset's statistics, a hash of its rows and the CPU where they were recorded (runs whose `run.json`
  was rebuilt from `args.md` and `dataset.json` have neither), and every run is normalised by its own
  dataset's mean; a row whose runs saw different rollouts lists each one.
- **Statistics:** each cell is the mean +- the sample standard deviation (ddof 1) over seeds, with the
  number of seeds in brackets; one seed has no std. Aggregates over cases are rliable's (Agarwal et al.
  2021): the interquartile mean (IQM) and mean of normalised scores and the probability of improvement
  P(X+CODA > X) (the chance that a run of X+CODA on a case, drawn at random, beats a run of X on the same
  case, averaged over cases), each with a 95 % stratified-bootstrap interval over the same number of
  resamples. rliable needs as many seeds in every case, so an aggregate takes the cases with the seed
  count that gives the most scores, two seeds or more where any case has them (the bootstrap resamples
  seeds within a case, so one seed gives no interval); its cases x seeds column says how many cases that
  leaves out. The count of same-seed pairs that X+CODA wins is a separate figure. A setting run on one
  seed (the alpha sweep) gives no seed-level claim: its gaps are compared with the seed-to-seed spread
  of the three-seed cases.
- Mean and max: the dataset's episode returns.
"""


def protocol_rows(table: dict) -> dict:
    """(task, dataset) -> column -> complete runs at the protocol's settings, every case of Table 1 included."""
    rows = {key: {} for key in PAPER_TABLE_1}
    for family, task, dataset, setting in table:
        if setting == "":
            rows.setdefault((task, dataset), {}).update(table[(family, task, dataset, "")])
    return dict(sorted(rows.items(), key=lambda kv: row_key(*kv[0])))


def main_table(table: dict, normalised: bool) -> str:
    """Table 1 in the paper's row order, every case; a cell not run yet says so."""
    # the paper's returns come from its own datasets, whose means are not ours: no paper column when normalised
    header = (
        "| task-dataset | mean / max | "
        + " | ".join(LABELS[c] if normalised else f"{LABELS[c]} | paper" for c in COLUMNS)
        + " |\n|---|---|"
        + ("---|" if normalised else "---|---|") * len(COLUMNS)
        + "\n"
    )
    lines = []
    for (task, dataset), columns in protocol_rows(table).items():
        rollouts = sorted(
            {
                (round(r.dataset["return_mean"], 1), round(r.dataset["return_max"], 1))
                for runs in columns.values()
                for r in runs
            }
        )  # several: rollouts on different CPUs
        paper = PAPER_TABLE_1.get((task, dataset))
        cells = []
        for i, column in enumerate(COLUMNS):
            runs = columns.get(column, [])
            value = fmt([r.normalised for r in runs], 3) if normalised else fmt([r.score for r in runs])
            cells += [value or "not run"] + (
                [] if normalised else [f"{paper[i][0]:.1f} +- {paper[i][1]:.1f}" if paper else ""]
            )
        mean_max = " or ".join(f"{mean:.1f} / {top:.1f}" for mean, top in rollouts) or "-"
        lines.append(f"| {task} {dataset} | {mean_max} | " + " | ".join(cells) + " |")
    return header + "\n".join(lines) + "\n"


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


def blocks(table: dict) -> dict:
    """(observability, family) -> (cases, {column: (seeds, cases) normalised scores}). rliable needs as many seeds
    in every case, so a group takes the largest block of cases x seeds: the seed count n, over the cases where
    both variants have n complete seeds or more, that gives the most scores (the more seeds on a tie). One seed
    per case gives no interval (the bootstrap resamples seeds within a case), so n = 1 only where no case has
    two."""
    out = {}
    for observability in ("full", "partial"):
        for family in ("omiga", "b3c"):
            cases = cases_run(table, family, observability)
            if not cases:
                continue
            seeds = [min(len(table[c][family]), len(table[c][f"{family}_coda"])) for c in cases]
            n = max(set(seeds), key=lambda k: (k > 1, k * sum(s >= k for s in seeds), k))
            cases = [c for c, s in zip(cases, seeds) if s >= n]
            out[(observability, family)] = (
                cases,
                {
                    column: np.array([[r.normalised for r in table[c][column][:n]] for c in cases]).T
                    for column in (family, f"{family}_coda")
                },
            )
    return out


def matched_pairs(base: list[Run], coda: list[Run]) -> list[tuple[Run, Run]]:
    """(X, X+CODA) of each seed both ran on the same rollout of the data."""
    by_seed = {r.seed: r for r in base}
    return [(by_seed[r.seed], r) for r in coda if r.seed in by_seed and same_rollout(by_seed[r.seed], r)]


def tie_or_sign(gap: float, se: float) -> int:
    """+1 or -1 for a gap beyond 2 standard errors of evaluation noise, 0 (a tie) within them."""
    return 0 if abs(gap) <= 2 * se else int(np.sign(gap))


def matched_gap(pairs: list[tuple[Run, Run]]) -> tuple[float, float]:
    """The mean gap X+CODA - X over matched pairs and its standard error from evaluation noise."""
    gaps = [c.score - b.score for b, c in pairs]
    se = np.sqrt(sum(b.score_se**2 + c.score_se**2 for b, c in pairs)) / len(pairs)
    return float(np.mean(gaps)), float(se)


def pairs_won(table: dict, family: str, observability: str) -> tuple[int, int, int]:
    """Same-seed, same-rollout pairs (case, seed) of the group in which X+CODA is ahead of X beyond the tie band,
    those tied, and all such pairs."""
    won = tied = total = 0
    for case in group_cases(table, family, observability):
        for b, c in matched_pairs(table[case].get(family, []), table[case].get(f"{family}_coda", [])):
            sign = tie_or_sign(c.score - b.score, np.hypot(b.score_se, c.score_se))
            won, tied, total = won + (sign > 0), tied + (sign == 0), total + 1
    return won, tied, total


def rliable_estimates(scores, function, reps: int):
    """rliable's point estimate and 95 % stratified-bootstrap interval, reproducibly seeded."""
    import warnings

    from rliable import library as rly

    warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)  # arch, under rliable 1.2
    handlers = logging.root.handlers[:]  # rliable logs through the root logger, which configures it on first use
    np.random.seed(0)  # arch draws some of its resamples from numpy's global generator
    point, interval = rly.get_interval_estimates(
        {"x": scores}, function, reps=reps, random_state=np.random.RandomState(0)
    )
    logging.root.handlers = handlers
    return np.ravel(point["x"]), np.asarray(interval["x"]).reshape(2, -1)


def mean_gain(coda: np.ndarray, base: np.ndarray) -> float:
    """The effect size beside a probability of improvement: mean normalised score of X+CODA minus X's."""
    return float(np.mean(coda) - np.mean(base))


def improvements(table: dict, reps: int) -> dict:
    """(observability, family) -> P(X+CODA > X), its interval, the block's size, the cases run (the block's and
    those with fewer seeds), and the same-seed pairs won."""
    from rliable import metrics

    out = {}
    for (observability, family), (cases, scores) in blocks(table).items():
        (p,), ((lo,), (hi,)) = rliable_estimates(
            (scores[f"{family}_coda"], scores[family]), metrics.probability_of_improvement, reps
        )
        (gain,), ((gain_lo,), (gain_hi,)) = rliable_estimates(
            (scores[f"{family}_coda"], scores[family]), mean_gain, reps
        )
        out[(observability, family)] = {
            "p": float(p),
            "lo": float(lo),
            "hi": float(hi),
            "gain": float(gain),
            "gain_lo": float(gain_lo),
            "gain_hi": float(gain_hi),
            "cases": len(cases),
            "seeds": scores[family].shape[0],
            "run": len(cases_run(table, family, observability)),
            "pairs": pairs_won(table, family, observability),
        }
    return out


def block_size(e: dict) -> str:
    """A block's cases x seeds, and how many cases were run where the block leaves some out."""
    return f"{e['cases']} x {e['seeds']}" + (f" (of {e['run']} cases run)" if e["run"] > e["cases"] else "")


def interval(lo: float, hi: float, seeds: int) -> str:
    """A 95 % interval; a bootstrap over one seed per case resamples nothing, so it gives none."""
    return f"[{lo:.3f}, {hi:.3f}]" if seeds > 1 else "(one seed: no interval)"


def aggregates(table: dict, reps: int, improvement: dict) -> str:
    """rliable's IQM and mean of normalised scores per group, and the probability of improvement."""
    from rliable import metrics

    groups = blocks(table)
    if not groups:
        return "No case has complete runs of both variants yet.\n"

    def aggregate(x):
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    lines = ["| observability | algorithm | cases x seeds | IQM [95 % CI] | mean [95 % CI] |", "|---|---|---|---|---|"]
    for (observability, family), (cases, scores) in groups.items():
        for column, matrix in scores.items():
            (iqm, mean), ((iqm_lo, mean_lo), (iqm_hi, mean_hi)) = rliable_estimates(matrix, aggregate, reps)
            seeds = matrix.shape[0]
            lines.append(
                f"| {observability} | {LABELS[column]} | {block_size(improvement[(observability, family)])} | "
                f"{iqm:.3f} {interval(iqm_lo, iqm_hi, seeds)} | {mean:.3f} {interval(mean_lo, mean_hi, seeds)} |"
            )
    lines += [
        "",
        "| observability | probability of improvement P(X+CODA > X) [95 % CI] | mean normalised gain [95 % CI] | "
        "cases x seeds | same-seed pairs won by X+CODA (tied) |",
        "|---|---|---|---|---|",
    ]
    for (observability, family), e in improvement.items():
        lines.append(
            f"| {observability}, X = {LABELS[family]} | {e['p']:.3f} {interval(e['lo'], e['hi'], e['seeds'])} | "
            f"{e['gain']:+.3f} {interval(e['gain_lo'], e['gain_hi'], e['seeds'])} | "
            f"{block_size(e)} | {e['pairs'][0]} of {e['pairs'][2]} ({e['pairs'][1]}) |"
        )
    return "\n".join(lines) + "\n" + gains_beside_the_papers(table)


def gains_beside_the_papers(table: dict) -> str:
    """Per partially observable B3C case, our communication gain beside the paper's, and whether B3C falls below
    the dataset's mean return, the paper's account of the largest gains (Sec. 4.3.1)."""
    lines = [
        "",
        "Per case under partial observability, B3C+CODA's gain over B3C (mean over seeds; ours at 1e5 iterations on "
        "our datasets, the paper's at 1e6 on its own), and B3C's score over the dataset's mean return (below 1: "
        "the baseline falls below the data, where the paper places communication's largest gains):",
        "",
        "| case | seeds | our gain | the paper's gain | our B3C / dataset mean |",
        "|---|---|---|---|---|",
    ]
    for key, columns in protocol_rows(table).items():
        base, coda = columns.get("b3c"), columns.get("b3c_coda")
        if key[0] in FULLY_OBSERVABLE or not base or not coda:
            continue
        paper = PAPER_TABLE_1.get(key)
        cited = f"{paper[3][0] - paper[1][0]:+.1f}" if paper else "-"
        gain = np.mean([r.score for r in coda]) - np.mean([r.score for r in base])
        below = np.mean([r.normalised for r in base])
        lines.append(
            f"| {key[0]} {key[1]} | {min(len(base), len(coda))} | {gain:+.1f} | {cited} | {below:.2f}"
            f"{' (below)' if below < 1 else ''} |"
        )
    rows = lines[5:]
    if not rows:
        return ""
    below = sum("(below)" in row for row in rows)
    lines += [
        "",
        f"Our B3C falls below its dataset's mean return in {below} of these {len(rows)} cases"
        + (
            ": the paper's account of its largest gains, B3C falling below the data, does not occur here."
            if below == 0
            else "."
        ),
    ]
    return "\n".join(lines) + "\n"


ABLATIONS = ("own", "others-shuffled", "others-mean", "self-only", "output-shuffled", "output-mean")


def same_rollout(a: Run, b: Run) -> bool:
    """Whether two runs trained on the same rollout of a dataset (the mean return tells rollouts apart; older
    records have no fingerprint)."""
    return round(a.dataset["return_mean"], 1) == round(b.dataset["return_mean"], 1)


def noise_band(r: Run) -> list[float] | None:
    """The actor's own returns that differ only by evaluation noise: on its training seed's episodes, on
    evaluation seeds 1-3 and, for a float16 copy, the run's final float32 evaluation of the same episodes."""
    if not r.noise_floor:
        return None
    band = [r.messages["own"][0], *r.noise_floor["own"]]
    if r.messages.get("actor_dtype") == "float16":
        band.append(r.evaluations[-1][1])
    return band


def relative_drop(r: Run) -> float:
    """How much the actor loses when what the others send is shuffled across environments, as a fraction of own."""
    return (r.messages["own"][0] - r.messages["others-shuffled"][0]) / abs(r.messages["own"][0])


def reliance(r: Run, runs: list[Run]) -> str:
    """Whether the actor relies on the others' messages: a drop from own to others-shuffled beyond its noise band
    (the spread of its own returns) and beyond the largest of its matched controls' (fully observable actors of
    the same algorithm and training length, whom the others can tell nothing new)."""
    band = noise_band(r)
    if "others-shuffled" not in r.messages or band is None:
        return "-"
    change = f"{-100 * relative_drop(r):+.0f} %"
    if r.args["task"] in FULLY_OBSERVABLE:
        return f"control: {change}"
    if r.messages["own"][0] - r.messages["others-shuffled"][0] <= max(band) - min(band):
        return f"no: {change}, within its noise"
    controls = [
        c
        for c in runs
        if c.args["task"] in FULLY_OBSERVABLE
        and c.column == r.column
        and c.args["iterations"] == r.args["iterations"]
        and "others-shuffled" in c.messages
        and noise_band(c) is not None
    ]
    if not controls:
        return f"not known: {change}, beyond its noise; no matched control yet"
    largest = max(max(relative_drop(c), 0.0) for c in controls)
    if relative_drop(r) <= largest:
        return f"no: {change}, not beyond the controls' largest drop ({100 * largest:.0f} %)"
    return f"yes: {change}, beyond its noise and the controls' largest drop ({100 * largest:.0f} %)"


def message_table(runs: list[Run], table: dict) -> str:
    """Every +CODA run's final actor under the message ablations, beside the same case's run without
    communication (same seed, trained on the same rollout of the dataset)."""
    rows = sorted(
        (r for r in runs if r.complete and r.messages and r.column.endswith("_coda")),
        key=lambda r: (r.column, row_key(r.args["task"], r.args["dataset"]), r.setting, r.seed),
    )
    if not rows:
        return "No +CODA run has its message evaluation yet.\n"
    lines = [
        "| run | observability | X, same seed | own, evaluation seeds 1-3 | " + " | ".join(ABLATIONS)
        + " | relies on the others' messages |",
        "|---|---|---|---|" + "---|" * len(ABLATIONS) + "---|",
    ]
    verdict = {r.name: reliance(r, rows) for r in rows}
    for r in rows:
        family = r.column.split("_")[0]
        base = [b.score for b in table[r.case].get(family, []) if b.seed == r.seed and same_rollout(b, r)]
        observability = "full" if r.args["task"] in FULLY_OBSERVABLE else "partial"
        cells = [f"{r.messages[m][0]:.1f}" if m in r.messages else "-" for m in ABLATIONS]
        floor = r.noise_floor["own"] if r.noise_floor else None
        spread = f"{min(floor):.1f}-{max(floor):.1f}" if floor else "-"
        lines.append(
            f"| {r.name} | {observability} | {f'{base[0]:.1f}' if base else '-'} | {spread} | "
            + " | ".join(cells)
            + f" | {verdict[r.name]} |"
        )
    verdicts = [verdict[r.name] for r in rows if r.args["task"] not in FULLY_OBSERVABLE]
    any_control = [c for c in rows if verdict[c.name].startswith("control")]
    controls = {c.column: [] for c in rows}
    for c in any_control:
        controls[c.column].append(f"{c.args['iterations']:.0e}".replace("e+0", "e"))
    widest = max(any_control, key=relative_drop, default=None)
    beyond_any = [
        r.name
        for r in rows
        if verdict[r.name].startswith("yes")
        and relative_drop(r) > max(relative_drop(c) for c in any_control if c.args["iterations"] == r.args["iterations"])
    ]
    halves = [abs(r.messages["own"][0] - r.evaluations[-1][1]) for r in rows if r.messages.get("actor_dtype") == "float16"]
    lines += [
        "",
        f"Of the {len(verdicts) - verdicts.count('-')} partially observable actors with the fair ablation and a noise "
        f"floor, {sum(v.startswith('yes') for v in verdicts)} rely on the others' messages beyond their noise and "
        f"their matched controls, {sum(v.startswith('no:') for v in verdicts)} do not, and "
        f"{sum(v.startswith('not known') for v in verdicts)} have no matched control yet. The matched controls: "
        + "; ".join(
            f"{LABELS[column]}: {len(lengths)} fully observable actor(s)"
            + (f" ({', '.join(f'{n} at {length} iterations' for length, n in Counter(lengths).items())})" if lengths else "")
            for column, lengths in controls.items()
        )
        + (
            f". A \"yes\" holds against these controls only; against the largest drop of any fully observable "
            f"control of either algorithm ({100 * relative_drop(widest):.0f} %, "
            f"{widest.name}), {len(beyond_any)} of them rely on the others' messages"
            + (f" ({', '.join(beyond_any)})" if beyond_any else "")
            if widest is not None
            else ""
        )
        + (
            f". A float16 copy's own return differs from its run's final float32 evaluation of the same episodes by "
            f"up to {max(halves):.1f} (median {np.median(halves):.1f}, over {len(halves)} float16 actors); that "
            f"difference is part of such an actor's noise band."
            if halves
            else "."
        ),
    ]
    return "\n".join(lines) + "\n"


PROBE_TEXT = """
**A probe of what the messages carry** (`python messages.py <actor> --probe probe.json`). Each committed
partially observable +CODA actor's evaluation episodes are recorded (32 on MuJoCo, 100 on predator-prey); for
every agent i a ridge regression, fitted on the first three quarters of the episodes and scored on the last,
predicts the state entries that o^i leaves out (on MuJoCo the joints beyond its K-hop view; on predator-prey,
whose state is the three predators' observations side by side, the other two's) from (a) o^i alone, (b) o^i with
the communication module's output that its policy layer reads, (c) o^i with its own encoding e^i (256 nonlinear
features of o^i alone) and (d) all three. R^2 is the mean over the agents; a gain's bracket holds the lowest of
the agents' 95 % bootstrap lower bounds (over the held-out episodes), and the last two columns count the agents
whose (d) - (c) interval lies above 0 and above what the control without communication gains (below the table).
The control (c) matters: a running gait couples the joints, so features of an agent's own joints predict much of
the others'. Only (d) - (c) says that the 8 numbers an agent hears hold, linearly, something about what it cannot
see that its own observation does not. Each fit's ridge penalty is chosen by four-fold cross-validation over the
training episodes, so that features too many for the rows (256 fitted on 75 predator-prey episodes of at most 50
steps) shrink instead of overfitting, and each held-out feature is clipped to its training range, so that a rarely
active unit of e^i does not extrapolate. On predator-prey (c) still lies a little below (a) (the table's
columns), so both gains are read there. What the probe does not show: that the policy uses it (the ablation above
asks that), or what a nonlinear read-out would find. The swimmer's actors (trained in its earlier joint axes) are
not probed.
"""


def probe_bars(probed: list[Run]) -> dict[str, float]:
    """task -> the bar a message's (d) - (c) must clear there: the largest upper bound of (d) - (c) among the
    agents of that task's control actors (trained without communication, whose policy layer stands in for the
    message), what a ridge fit gains from more features of o^i alone."""
    bars = {}
    for r in probed:
        if not r.args["comm"]:
            bars[r.args["task"]] = max(bars.get(r.args["task"], -np.inf), max(a["beyond_hi"] for a in r.probe["agents"]))
    return bars


def probe_table(runs: list[Run]) -> str:
    probed = sorted((r for r in runs if r.probe and r.probe.get("agents")), key=lambda r: r.name)
    if not probed:
        return ""
    bars = probe_bars(probed)
    lines = [
        "| run | R^2 (a) o^i | (b) o^i + message | gain (b) - (a) | (c) o^i + own encoding | (d) all | "
        "gain (d) - (c) | agents with (d) - (c) above 0 | agents with (d) - (c) above the control's |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in probed:
        agents = r.probe["agents"]

        def mean(key):
            return float(np.mean([a[key] for a in agents]))

        if not r.args["comm"]:
            beyond_control = "(the control)"
        elif r.args["task"] in bars:
            beyond_control = f"{sum(a['beyond_lo'] > bars[r.args['task']] for a in agents)} of {len(agents)}"
        else:
            beyond_control = "no control on this task"
        lines.append(
            f"| {r.name} | {mean('r2_obs'):.3f} | {mean('r2_obs_and_message'):.3f} | {mean('difference'):+.3f} "
            f"[{min(a['lo'] for a in agents):+.3f}] | {mean('r2_obs_and_own_encoding'):.3f} | {mean('r2_all'):.3f} | "
            f"{mean('beyond_own_encoding'):+.3f} [{min(a['beyond_lo'] for a in agents):+.3f}] | "
            f"{sum(a['beyond_lo'] > 0 for a in agents)} of {len(agents)} | {beyond_control} |"
        )
    controls = [r for r in probed if not r.args["comm"]]
    if controls:
        lines += [
            "",
            f"The controls without communication ({', '.join(r.name for r in controls)}: B3C or OMIGA without "
            "communication on the case and seed of a probed +CODA actor): the policy layer's output, 256 features "
            "of e^i and so of o^i alone, stands in for the message. Their (d) - (c) is what a ridge fit gains from "
            "more features of o^i alone; the last column counts an agent only where its (d) - (c) interval lies "
            "above the largest upper bound among the control agents of the same task ("
            + ", ".join(f"{task}: {bar:+.3f}" for task, bar in sorted(bars.items()))
            + "). A control on one task is no bar for another, whose agents leave other joints unobserved.",
        ]
    return PROBE_TEXT + "\n".join(lines) + "\n"


def rerun_table(runs: list[Run], reruns: list[Run]) -> str:
    """Each finished rerun's score beside the committed run of the same setting and seed."""
    committed = {(r.column, r.case, r.seed): r for r in runs if r.complete}
    lines = [
        f"| {r.name} | {committed[key].score:.1f} | {r.score:.1f} | {committed[key].dataset['return_mean']:.1f} / "
        f"{r.dataset['return_mean']:.1f} |"
        for r in reruns
        if r.complete and (key := (r.column, r.case, r.seed)) in committed
    ]
    if not lines:
        return ""
    return (
        "\nThe runs named `__rerun` (`python sweep.py --suite reruns`) train a committed +CODA run's setting and "
        "seed again, with the current code, to keep the final actor that runs recorded before the ablations did "
        "not keep; they are not pooled into Table 1. Their scores beside the committed runs' (each run.json names "
        "the commit of the code it ran), and the mean return of the dataset each saw (another where a CPU with "
        "other kernels rolled it out):\n\n"
        "| rerun | committed score | rerun score | dataset mean, committed / rerun |\n|---|---|---|---|\n"
        + "\n".join(lines)
        + "\n"
    )


def alpha_sweep(runs: list[Run]) -> tuple[dict, dict]:
    """(task, dataset) -> column -> alpha -> scores, for every B3C case run off Table 2's alpha, and (task, dataset)
    -> Table 2's alpha. Only the seeds the sweep ran count, at Table 2's alpha too, so that every alpha is
    compared on the same seeds."""
    swept = defaultdict(set)  # (task, dataset, column) -> seeds run at some other alpha
    for r in runs:
        if r.complete and r.setting.startswith("alpha") and r.column in ("b3c", "b3c_coda"):
            swept[(r.args["task"], r.args["dataset"], r.column)].add(r.seed)
    alpha_runs, table_2 = defaultdict(lambda: defaultdict(lambda: defaultdict(list))), {}
    for r in runs:
        task, dataset = r.args["task"], r.args["dataset"]
        if (
            r.complete
            and r.seed in swept.get((task, dataset, r.column), ())
            and (r.setting == "" or r.setting.startswith("alpha"))
        ):
            alpha_runs[(task, dataset)][r.column][float(r.in_effect["alpha"])].append(r.score)
            if r.in_effect["alpha_source"] == "paper Table 2":
                table_2[(task, dataset)] = float(r.in_effect["alpha"])
    return alpha_runs, table_2


def alpha_table(alpha_runs: dict, table_2: dict) -> str:
    lines = ["| task-dataset | alpha | B3C | B3C+CODA |", "|---|---|---|---|"]
    for (task, dataset), columns in sorted(alpha_runs.items()):
        for alpha in sorted({a for alphas in columns.values() for a in alphas}):
            label = f"{alpha:g}" + (" (Table 2)" if alpha == table_2.get((task, dataset)) else "")
            lines.append(
                f"| {task} {dataset} | {label} | "
                + " | ".join(fmt(columns.get(column, {}).get(alpha, [])) for column in ("b3c", "b3c_coda"))
                + " |"
            )
    return "\n".join(lines) + "\n"


def settings_table(table: dict) -> str:
    """Cases run off the protocol's settings (an alpha sweep, another observation convention, another run length),
    with the dataset mean each variant's runs saw (two where its runs saw rollouts from different CPUs)."""
    cases = sorted(c for c in table if c[3] != "")
    if not cases:
        return "None yet.\n"
    lines = [
        "| algorithm | task-dataset | setting | without comm | with comm | dataset mean, without / with |",
        "|---|---|---|---|---|---|",
    ]
    for family, task, dataset, setting in cases:
        columns = table[(family, task, dataset, setting)]
        without, with_comm = columns.get(family, []), columns.get(family + "_coda", [])
        means = " / ".join(
            " or ".join(sorted({f"{r.dataset['return_mean']:.1f}" for r in runs})) or "-"
            for runs in (without, with_comm)
        )
        lines.append(
            f"| {LABELS[family]} | {task} {dataset} | {setting} | {fmt([r.score for r in without])} | "
            f"{fmt([r.score for r in with_comm])} | {means} |"
        )
    return "\n".join(lines) + "\n"


def status(runs: list[Run], reruns: list[Run]) -> str:
    """Runs complete per suite of sweep.py, and which of its cases (every seed, both variants) are complete."""
    complete = {r.name for r in runs + reruns if r.complete}
    lines = ["| suite | runs complete | cases complete | cases to finish |", "|---|---|---|---|"]
    for name in sweep.SUITES:
        cases = defaultdict(list)
        for spec in sweep.suite(name):
            cases[(LABELS[spec.algorithm], spec.task, spec.dataset)].append(spec.name in complete)
        done = [f"{a} {t} {d}" for (a, t, d), flags in cases.items() if all(flags)]
        to_do = [f"{a} {t} {d} ({sum(flags)}/{len(flags)})" for (a, t, d), flags in cases.items() if not all(flags)]
        runs_done = sum(map(sum, cases.values()))
        lines.append(
            f"| {name} | {runs_done}/{sum(map(len, cases.values()))} | {', '.join(done) or '-'} | "
            f"{', '.join(to_do) or '-'} |"
        )
    partial = [
        f"{r.name} ({r.evaluations[-1][0] if r.evaluations else 0:,} iterations)"
        for r in runs + reruns
        if not r.complete
    ]
    text = (
        f"{len(complete)} runs complete in all (reruns included). Suites of `sweep.py`:\n\n" + "\n".join(lines) + "\n"
    )
    return text + (f"\nUnfinished: {', '.join(partial)}.\n" if partial else "")


# ---------------------------------------------------------------------------------------------------
# figures


def dataset_mean_of(runs: list, key: str) -> float:
    """A dataset statistic averaged over the runs (runs made on different CPUs saw different rollouts)."""
    return float(np.mean([r.dataset[key] for r in runs]))


def save(fig, name: str, figures: str) -> str:
    """Write a PNG with no software or date stamp (the same figure gives the same bytes); its path from RESULTS.md."""
    path = os.path.join(figures, name)
    fig.savefig(path, dpi=90, metadata={"Software": None})
    return os.path.relpath(path, os.path.dirname(os.path.dirname(figures)))


def learning_curves(table: dict, figures: str, plt, family: str = "", name: str = "learning_curves.png") -> str:
    """Every case's evaluations (of one algorithm family if given): mean over seeds, band from lowest to highest."""
    cases = sorted((c for c in table if c[0] == family or not family), key=lambda c: (c[0], row_key(c[1], c[2]), c[3]))
    cols = 3
    fig, axes = plt.subplots(
        (len(cases) + cols - 1) // cols,
        cols,
        figsize=(4.2 * cols, 3 * ((len(cases) + cols - 1) // cols)),
        squeeze=False,
    )
    for ax, case in zip(axes.flat, cases):
        for column, runs in sorted(table[case].items()):
            x = np.array([e[0] for e in runs[0].evaluations])
            y = np.array([[e[1] for e in r.evaluations] for r in runs if len(r.evaluations) == len(x)])
            (line,) = ax.plot(x, y.mean(0), label=f"{LABELS[column]} ({len(y)})")
            ax.fill_between(x, y.min(0), y.max(0), alpha=0.2, color=line.get_color())
        ax.axhline(dataset_mean_of(sum(table[case].values(), []), "return_mean"), color="k", ls=":", lw=1)
        ax.set_title(" ".join(filter(None, (LABELS[case[0]], *case[1:]))), fontsize=9)
        ax.legend(fontsize=7)
    for ax in axes.flat[len(cases) :]:
        ax.axis("off")
    fig.supxlabel("iteration")
    fig.supylabel("evaluation return")
    fig.tight_layout()
    return save(fig, name, figures)


def figure_4(table: dict, figures: str, plt) -> str:
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, observability in zip(axes, ("full", "partial")):
        cases = [c for c in table if c[3] == "" and ((c[1] in FULLY_OBSERVABLE) == (observability == "full"))]
        means, ratios = [], []
        for column in COLUMNS:
            scores = [np.mean([r.normalised for r in table[c][column]]) for c in cases if table[c].get(column)]
            means.append(np.mean(scores) if scores else 0.0)
            ratios += [
                dataset_mean_of(table[c][column], "return_max") / dataset_mean_of(table[c][column], "return_mean")
                for c in cases
                if table[c].get(column)
            ]
        ax.bar(
            [LABELS[c] for c in COLUMNS],
            means,
            color=["tab:blue", "tab:red", "tab:blue", "tab:red"],
            alpha=0.8,
            hatch=["", "", "//", "//"],
        )
        ax.axhline(1.0, color="k", ls=":", label="dataset mean")
        if ratios:
            ax.axhline(float(np.mean(ratios)), color="g", ls=":", label="dataset max")
        ax.set_title(f"{observability} observability", fontsize=10)
        ax.set_ylabel("normalised score")
        ax.tick_params(axis="x", labelsize=8)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save(fig, "figure4_normalised_scores.png", figures)


def cv_and_gain(table: dict) -> list[tuple[float, float, str, int]]:
    """(dataset CV, normalised gain of B3C+CODA over B3C, label, seeds of the variant with fewer) per partially
    observable MuJoCo case (Fig. 5)."""
    points = []
    for (family, task, dataset, setting), columns in sorted(table.items()):
        if (
            family == "b3c"
            and setting == ""
            and task not in FULLY_OBSERVABLE
            and task.startswith(("hc", "sw"))
            and columns.get("b3c")
            and columns.get("b3c_coda")
        ):
            gain = np.mean([r.normalised for r in columns["b3c_coda"]]) - np.mean(
                [r.normalised for r in columns["b3c"]]
            )
            seeds = min(len(columns["b3c"]), len(columns["b3c_coda"]))
            points.append(
                (dataset_mean_of(columns["b3c"] + columns["b3c_coda"], "cv"), float(gain), f"{task} {dataset}", seeds)
            )
    return points


def rank_correlation(points: list, reps: int) -> dict | None:
    """Spearman's rho of gain against CV, with a 95 % bootstrap interval over the cases (resampled with
    replacement; resamples whose CVs or gains are all equal are skipped). None below 3 cases or when rho
    is undefined."""
    from scipy.stats import spearmanr

    cvs, gains = np.array([p[0] for p in points]), np.array([p[1] for p in points])
    if len(points) < 3 or len(set(cvs)) == 1 or len(set(gains)) == 1:
        return None
    rng, resampled = np.random.default_rng(0), []
    for _ in range(reps):
        pick = rng.integers(len(points), size=len(points))
        if len(set(cvs[pick])) > 1 and len(set(gains[pick])) > 1:
            resampled.append(spearmanr(cvs[pick], gains[pick])[0])
    lo, hi = np.percentile(resampled, [2.5, 97.5])
    rho = float(spearmanr(cvs, gains)[0])
    permutations = np.random.default_rng(1)  # its own fixed stream: the interval's does not move it
    permuted = [spearmanr(cvs, permutations.permutation(gains))[0] for _ in range(reps)]
    seeds = [p[3] for p in points]
    return {
        "rho": rho,
        "p_permutation": float(np.mean(np.array(permuted) >= rho)),  # one-sided: rho this large by chance
        "lo": float(lo),
        "hi": float(hi),
        "cases": len(points),
        "seed_counts": sorted(set(seeds)),
        "few_seeds": sum(n < 3 for n in seeds),
    }


def figure_5(points: list, correlation: dict | None, figures: str, plt) -> tuple[str, str]:
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for cv, gain, label, _ in points:
        ax.scatter(cv, gain, color="tab:red")
        ax.annotate(label, (cv, gain), fontsize=7)
    ax.axhline(0, color="k", lw=0.5)
    ax.set(xlabel="coefficient of variation of the dataset's returns", ylabel="normalised gain, B3C+CODA - B3C")
    fig.tight_layout()
    if correlation is None:
        text = (
            f"{len(points)} partially observable MuJoCo datasets have both variants so far; a rank correlation "
            f"needs 3 with CVs and gains that are not all equal."
        )
    else:
        text = (
            f"Spearman rank correlation over {correlation['cases']} of the paper's 18 datasets: "
            f"{correlation['rho']:.2f} [95 % bootstrap interval over the datasets {correlation['lo']:.2f}, "
            f"{correlation['hi']:.2f}]; a permutation test of the gains against the CVs gives one-sided "
            f"p = {correlation['p_permutation']:.3f}."
        )
    return save(fig, "figure5_gain_against_cv.png", figures), text


def colour(column: str) -> str:
    """One colour per variant across the 1e6 figure's line styles: without communication blue, with it red."""
    return "tab:red" if column.endswith("_coda") else "tab:blue"


def long_runs_section(table: dict, runs: list[Run], reruns: list[Run], figures: str, plt) -> str:
    """Each run of 1e6 iterations, finished (solid) or parked (dashed), a rerun paler, beside the same case's 1e5
    runs (dotted, mean over seeds), and the CPU whose rollout of the dataset each trained on."""
    long_runs = [
        (r, rerun)
        for rerun, group in ((False, runs), (True, reruns))
        for r in group
        if "iterations" in r.case[3] and r.evaluations
    ]
    finished, unfinished = any(r.complete for r, _ in long_runs), any(not r.complete for r, _ in long_runs)
    paragraphs = [] if finished else ["No 1e6 run has finished yet (`python sweep.py --suite headline-1e6`)."]
    if not long_runs:
        return paragraphs[0] + "\n"
    cases = sorted({r.case for r, _ in long_runs})
    fig, axes = plt.subplots(1, len(cases), figsize=(6.5 * len(cases), 4.4), squeeze=False)
    for ax, case in zip(axes.flat, cases):
        for column, runs in sorted(table.get(case[:3] + ("",), {}).items()):
            x = np.array([e[0] for e in runs[0].evaluations])
            y = np.array([[e[1] for e in r.evaluations] for r in runs if len(r.evaluations) == len(x)])
            ax.plot(x, y.mean(0), ":", color=colour(column), label=f"{LABELS[column]}, 1e5 iterations ({len(y)})")
        for run, rerun in (pair for pair in long_runs if pair[0].case == case):
            x, y = zip(*((e[0], e[1]) for e in run.evaluations))
            status = "1e6 iterations" if run.complete else f"unfinished (at {x[-1]:,})"
            ax.plot(
                x,
                y,
                "-" if run.complete else "--",
                color=colour(run.column),
                alpha=0.5 if rerun else 1.0,
                label=f"{LABELS[run.column]}{' rerun' if rerun else ''}, {status}, data mean "
                f"{run.dataset['return_mean']:.1f}",
            )
        ax.set(title=" ".join((LABELS[case[0]], case[1], case[2])), xlabel="iteration", ylabel="evaluation return")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=2)  # below the axes, off the curves
    fig.tight_layout()
    styles = (
        ["solid: 1e6 iterations, evaluated every 5e4"] * finished
        + ["dashed: a parked 1e6 run's evaluations so far"] * unfinished
        + ["dotted: the same case at 1e5"]
    )
    rows = [
        f"| {r.name} | {r.record['starts'][-1]['cpu']} | {r.dataset['return_mean']:.1f} / "
        f"{r.dataset['return_max']:.1f} | "
        + (f"{r.score:.1f}" if r.complete else f"unfinished: {r.evaluations[-1][1]:.1f} at {r.evaluations[-1][0]:,}")
        + " |"
        for r, _ in sorted(long_runs, key=lambda pair: (pair[0].case, pair[1], pair[0].column))
    ]
    paragraphs += [
        f"{'; '.join(styles).capitalize()}; a paler line is a rerun.",
        f"![1e6 runs]({save(fig, 'long_runs.png', figures)})",
        "The CPU each ran on rolled out the dataset it trained on (an Intel Xeon's rollout differs from "
        "an AMD EPYC's, [docs/datasets.md](docs/datasets.md)), so only runs with the same dataset mean "
        "compare as a pair:",
        "| 1e6 run | CPU | dataset mean / max | score (mean of the last three evaluations) |\n"
        "|---|---|---|---|\n" + "\n".join(rows),
    ]
    return "\n\n".join(paragraphs) + "\n"


def parked_text(parked: list[Run]) -> str:
    """The evaluations so far of each parked run (not scores: a run is scored at its end)."""
    lines = [
        f"- {r.name}: " + ", ".join(f"{e[1]:.1f} at {e[0]:,}" for e in r.evaluations) for r in parked if r.evaluations
    ]
    if not lines:
        return ""
    return (
        "\nParked (`sweep.py --park`), to be resumed; evaluation returns so far, at iteration:\n\n"
        + "\n".join(lines)
        + "\n"
    )


def figure_3(alpha_runs: dict, figures: str, plt) -> str:
    fig, axes = plt.subplots(1, len(alpha_runs), figsize=(4.5 * len(alpha_runs), 3.2), squeeze=False)
    for ax, ((task, dataset), columns) in zip(axes.flat, sorted(alpha_runs.items())):
        for column, alphas in columns.items():
            xs = sorted(alphas)
            ax.plot(xs, [np.mean(alphas[x]) for x in xs], marker="o", label=LABELS[column])
        ax.set_xscale("log", base=2)
        ax.set(title=f"{task} {dataset}", xlabel="alpha", ylabel="score")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save(fig, "figure3_alpha.png", figures)


# what a verdict calls an interval above, below and around the value of no effect, by what the interval measures
VERDICT_WORDS = {
    "gain": ("a clear gain", "a clear loss", "no gain: the interval lies inside [0.4, 0.6]"),
    "correlation": (
        "a clear positive correlation",
        "a clear negative correlation",
        "no correlation: the interval lies inside [-0.2, 0.2]",
    ),
}
# An interval that includes the value of no effect supports "no effect" only where it is narrow: inside this band
# (a probability of improvement within 0.1 of a coin flip, a rank correlation within 0.2 of none); a wider one is
# inconclusive, whatever the paper finds
NO_EFFECT_BAND = {"gain": (0.4, 0.6), "correlation": (-0.2, 0.2)}


def fewer_seeds(few: int, of: int) -> str:
    """The open verdict of a claim whose every case has run, `few` of them on fewer than the paper's three seeds."""
    return f"open: {few} of the {of} cases have fewer than the paper's three seeds"


def interval_verdict(
    estimate: dict | None,
    null: float,
    cases: int,
    of: int,
    gain_expected: bool,
    in_interval: int | None = None,
    effect: str = "gain",
    few_seeds: int = 0,
) -> str:
    """The verdict on a claim that rests on an interval: whether it excludes the value of no effect. It stays open
    until the interval covers all `of` cases (`in_interval` of the `cases` run, where that is fewer) and none of
    them has fewer than the paper's three seeds (`few_seeds` do). `effect` (a key of VERDICT_WORDS) names what
    the interval measures: a probability of improvement or a correlation."""
    if estimate is None:
        return "open: no case run yet"
    if estimate.get("seeds", 3) < 2:
        return f"open: {cases} of {of} cases run, on one seed: no interval"
    above, below, around = VERDICT_WORDS[effect]
    band = NO_EFFECT_BAND[effect]
    if estimate["lo"] > null:
        found = above
    elif estimate["hi"] < null:
        found = below
    elif band[0] <= estimate["lo"] and estimate["hi"] <= band[1]:
        found = around
    else:
        found = None  # includes no effect, and effects too large to call none
    if found is None:
        verdict = f"inconclusive (the interval includes {null:g} and reaches beyond [{band[0]:g}, {band[1]:g}])"
    else:
        verdict = ("reproduced" if found == (above if gain_expected else around) else "not reproduced") + f" ({found})"
    covered = cases if in_interval is None else in_interval
    if covered < of:
        return f"open: {cases} of {of} cases run; so far {verdict}"
    return f"{fewer_seeds(few_seeds, of)}; so far {verdict}" if few_seeds else verdict


def claims(table: dict, improvement: dict, alpha_runs: dict, table_2: dict, correlation: dict | None) -> str:
    """The paper's claims, one row each: our evidence, how much of it there is, and a verdict by the rule the
    row states."""
    rows = protocol_rows(table)
    four = [(key, columns) for key, columns in rows.items() if all(columns.get(c) for c in COLUMNS)]

    def mean_and_se(runs):
        return float(np.mean([r.score for r in runs])), float(np.sqrt(sum(r.score_se**2 for r in runs)) / len(runs))

    beats = []  # the better CODA variant against the better baseline, beyond the tie band
    for _, columns in four:
        (coda, coda_se), (base, base_se) = (
            max((mean_and_se(columns[c]) for c in variants), key=lambda m: m[0])
            for variants in (("omiga_coda", "b3c_coda"), ("omiga", "b3c"))
        )
        beats.append(tie_or_sign(coda - base, np.hypot(coda_se, base_se)))
    best, level_1 = sum(b > 0 for b in beats), sum(b == 0 for b in beats)
    few_seeds_1 = sum(min(len(columns[c]) for c in COLUMNS) < 3 for _, columns in four)
    verdict_1 = (
        f"open: {len(four)} of 33 cases have all four variants"
        if len(four) < 33
        else fewer_seeds(few_seeds_1, 33)
        if few_seeds_1
        else "reproduced"
        if best >= 31
        else f"not reproduced ({best} of 33)"
    )
    full = []  # fully observable OMIGA cases with matched (same seed, same rollout) pairs
    for key, columns in rows.items():
        pairs = matched_pairs(columns.get("omiga", []), columns.get("omiga_coda", []))
        if key[0] in FULLY_OBSERVABLE and pairs:
            full.append((key, pairs))
    signs = [tie_or_sign(*matched_gap(pairs)) for _, pairs in full]
    ahead, behind, tied = signs.count(1), signs.count(-1), signs.count(0)
    # the paper's Table 1 read by the same rule (its text's 6 and 2 do not follow from its table's signs)
    paper_gains = [PAPER_TABLE_1[key][2][0] - PAPER_TABLE_1[key][0][0] for key, _ in full]
    paper_ahead, paper_behind = sum(g > 0 for g in paper_gains), sum(g < 0 for g in paper_gains)
    same_sign = sum(g == int(np.sign(p)) for g, p in zip(signs, paper_gains))
    case_seeds = [len(pairs) for _, pairs in full]
    seeds_2, few_seeds_2 = sorted(set(case_seeds)), sum(n < 3 for n in case_seeds)
    verdict_2 = (
        f"open: {len(full)} of 12 cases run"
        if len(full) < 12
        else fewer_seeds(few_seeds_2, 12)
        if few_seeds_2
        else "reproduced"
        if ahead >= 6 and behind <= 2
        else "not reproduced"
    )

    def improvement_row(claim, key, of, gain_expected):
        e = improvement.get(key)
        evidence = (
            f"P(X+CODA > X) = {e['p']:.3f} {interval(e['lo'], e['hi'], e['seeds'])}, mean normalised gain "
            f"{e['gain']:+.3f} {interval(e['gain_lo'], e['gain_hi'], e['seeds'])}; X+CODA ahead in {e['pairs'][0]} "
            f"of {e['pairs'][2]} same-seed pairs, {e['pairs'][1]} tied"
            if e
            else "-"
        )
        size = block_size(e) if e else "0"
        verdict = interval_verdict(e, 0.5, e["run"] if e else 0, of, gain_expected, e["cases"] if e else None)
        return f"| {claim} | {evidence} | {size} | {verdict} |"

    alpha_lines = []
    for (task, dataset), columns in sorted(alpha_runs.items()):
        b3c, coda = columns.get("b3c", {}), columns.get("b3c_coda", {})
        if 8.0 in b3c and 4.0 in b3c and coda:
            best_alpha = max(coda, key=lambda a: np.mean(coda[a]))
            alpha_lines.append(
                f"{task} {dataset}: B3C {np.mean(b3c[4.0]):.1f} at alpha 4, {np.mean(b3c[8.0]):.1f} at 8; "
                f"B3C+CODA best at alpha {best_alpha:g}"
            )
    seeds_alpha = sorted(
        {len(v) for columns in alpha_runs.values() for alphas in columns.values() for v in alphas.values()}
    )
    correlation_evidence = (
        f"Spearman rho = {correlation['rho']:.2f} [{correlation['lo']:.2f}, {correlation['hi']:.2f}] (bootstrap "
        f"over cases); permutation p = {correlation['p_permutation']:.3f} (one-sided)"
        if correlation
        else "-"
    )
    correlation_size = (
        f"{correlation['cases']} x {'/'.join(map(str, correlation['seed_counts']))}" if correlation else "0"
    )
    correlation_verdict = interval_verdict(
        correlation,
        0.0,
        correlation["cases"] if correlation else 0,
        18,
        True,
        effect="correlation",
        few_seeds=correlation["few_seeds"] if correlation else 0,
    )
    lines = [
        "| the paper's claim | our evidence | cases x seeds | verdict |",
        "|---|---|---|---|",
        f"| B3C+CODA or OMIGA+CODA beats both baselines in 31 of the 33 cases (Sec. 4.2, Table 1) | "
        f"the better CODA variant "
        f"beats the better baseline (mean over seeds) in {best} of the {len(four)} cases with all four, "
        f"level (within 2 standard errors) in {level_1} | "
        f"{len(four)} of 33 | {verdict_1} |",
        f"| OMIGA+CODA improves on OMIGA in 6 of the 12 fully observable cases and falls behind in 2 (Sec. 4.2) | "
        f"ahead in {ahead}, behind in {behind}, tied in {tied} of {len(full)} cases (mean gap over the same-seed, "
        f"same-rollout pairs; a tie within 2 standard errors); the paper's Table 1 read by sign: ahead in "
        f"{paper_ahead}, behind in {paper_behind}; ours agrees with the paper's sign in {same_sign} of the "
        f"{len(full)} | {len(full)} x "
        f"{'/'.join(map(str, seeds_2)) or 0} | {verdict_2} |",
        improvement_row(
            "Under partial observability communication improves B3C (Sec. 4.2, 4.3.1, Fig. 4)",
            ("partial", "b3c"),
            21,
            True,
        ),
        improvement_row(
            "With full observability B3C gains little from communication (Sec. 4.2, 4.3.1)", ("full", "b3c"), 12, False
        ),
        improvement_row(
            "Under partial observability OMIGA gains little from communication (Sec. 4.2)",
            ("partial", "omiga"),
            21,
            False,
        ),
        f"| B3C falls at a high alpha while B3C+CODA stays robust, best at alpha 8 (Sec. 4.3.2, Fig. 3) | "
        f"{'; '.join(alpha_lines) or '-'} | {len(alpha_runs)} x {'/'.join(map(str, seeds_alpha)) or 0} | "
        f"open: one seed per alpha, no seed-level claim (compare the gaps with the three-seed cases' spread) |",
        f"| The communication gain grows with the CV of the dataset's returns (Sec. 4.3.3, Fig. 5) | "
        f"{correlation_evidence} | "
        f"{correlation_size} (of the paper's 18 datasets) | "
        f"{correlation_verdict} |",
    ]
    rule = (
        "Verdicts: an interval claim is reproduced when the 95 % interval excludes the value of no effect (0.5 "
        "for a probability of improvement, 0 for a correlation) on the side the paper finds; where the paper finds "
        "no gain, only an interval inside [0.4, 0.6] ([-0.2, 0.2] for a correlation) supports it, and an interval "
        "that includes the value of no effect but reaches beyond that band is inconclusive. A count claim counts "
        "same-seed pairs on the same rollout of the data, and calls a gap within 2 standard errors of the two "
        "scores' evaluation noise (3 evaluations of 32 episodes each) a tie. Until every case of a claim has run "
        "with the paper's three seeds its verdict is open, with what the cases so far show."
    )
    suites = (
        "The suites of `sweep.py` that bring the claims their missing runs: `omiga-full-seeds` the OMIGA count; "
        "`b3c-partial-seeds` B3C under partial observability and Fig. 5; `b3c-full` B3C under full observability; "
        "`omiga-partial` OMIGA under partial observability; all of these and `predator-prey` the 31-of-33 claim."
    )
    return "\n".join(lines) + "\n\n" + rule + "\n\n" + suites + "\n"


# ---------------------------------------------------------------------------------------------------


def report(root: str = RESULTS, reps: int = 2000) -> str:
    """RESULTS.md's text and the README's results block; writes the figures. `reps`: bootstrap resamples of
    every interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs, reruns = read_runs(root), read_reruns(root)
    parked, parked_reruns = read_parked(root), read_parked(os.path.join(root, "reruns"))
    table = by_case(runs)
    figures = os.path.join(root, "figures")
    os.makedirs(figures, exist_ok=True)
    improvement = improvements(table, reps) if table else {}
    alpha_runs, table_2 = alpha_sweep(runs)
    points = cv_and_gain(table)
    correlation = rank_correlation(points, reps)
    parts = [
        "# Results\n\n",
        "Generated by `python results.py` from `results/`; do not edit by hand. The analysis of "
        "what agrees with the paper and what does not, case by case, is [results/analysis.md](results/analysis.md)."
        "\n\n## The paper's claims\n\n",
        claims(table, improvement, alpha_runs, table_2, correlation),
        "\n",
        protocol(),
        "\n## Status\n\n",
        status(runs, reruns),
        parked_text(parked + parked_reruns),
    ]
    if table:
        parts += [
            "\n## Table 1: returns\n\n",
            main_table(table, normalised=False),
            "\n## Table 1: normalised scores (score / dataset mean)\n\n",
            main_table(table, normalised=True),
            "\n## Aggregates (rliable)\n\n",
            aggregates(table, reps, improvement),
            "\n## What the messages carry\n\n",
            MESSAGES_TEXT,
            message_table(runs + reruns, table),
            probe_table(runs + reruns),
            rerun_table(runs, reruns),
            "\n## Other settings\n\n",
            settings_table(table),
        ]
        parts += [
            f"\n## Figures\n\nLearning curves: mean over seeds, band from the lowest to the highest seed, "
            f"dotted line at "
            f"the dataset's mean return.\n\n![learning curves]({learning_curves(table, figures, plt)})\n",
            f"\n![normalised scores, as the paper's Fig. 4]({figure_4(table, figures, plt)})\n",
        ]
        path, text = figure_5(points, correlation, figures, plt)
        parts += [f"\n![communication gain against CV, as the paper's Fig. 5]({path})\n\n{text}\n"]
        parts += [
            "\n## The paper's protocol: 1e6 iterations\n\n",
            long_runs_section(table, runs + parked, reruns + parked_reruns, figures, plt),
        ]
        if alpha_runs:
            parts += [
                "\n## Score against alpha (the paper's Fig. 3)\n\nB3C's RL coefficient alpha (Eq. 7; a higher alpha "
                "weighs the critic more against behaviour cloning), on the seeds the sweep ran.\n\n",
                alpha_table(alpha_runs, table_2),
                f"\n![score against alpha, as the paper's Fig. 3]({figure_3(alpha_runs, figures, plt)})\n",
            ]
    docs = {}
    for family in ("b3c", "omiga"):
        ran = any(case[0] == family for case in table)
        curves = learning_curves(table, figures, plt, family, f"learning_curves_{family}.png") if ran else ""
        docs[family] = algorithm_results(table, family, curves)
    plt.close("all")
    return "".join(parts), readme_table(table, improvement), docs


MESSAGES_TEXT = """Each +CODA run's final actor (`results/<run>/actor.pt`) evaluated on its training seed's
evaluation episodes with what it hears replaced (`python messages.py <actor> --messages <ablation>`), beside the same
seed's run without communication on the same rollout of the dataset (`-` where there is none: most reruns
rolled out their data on another CPU than the committed runs). `others-shuffled`, `others-mean` and
`self-only` keep every agent's own message c^i and replace only what the other agents send: their messages of
another evaluation environment (a new derangement every step), their mean over the environments, or nothing
(attention on the agent itself). A drop from `own` to `others-shuffled` measures how much the actor relies on
what the others send, not what that carries: on the controls, the fully observable and expert cases, the
others can tell an agent nothing new, yet an actor may still compute with their messages (the fully observable
rows below). Only a drop beyond the controls' says that the messages carry what an agent cannot observe.
`output-shuffled` and `output-mean` replace the communication module's whole output, the agent's own message
included, so a drop there does not say that the others' messages matter. The noise floor of `own`: the same
actor on evaluation seeds 1-3 (32 episodes each, 100 on predator-prey), lowest to highest, where measured (`-`
elsewhere; `python messages.py <actor> --seed <1, 2 or 3>`, which sweep.py runs for every new +CODA run); a drop
within that range is evaluation noise. Runs recorded before the fair
ablation have only the output ablations (`-`: not measured); the reruns (`__rerun`) measure them on seed 0 of
those cases. The last column gives the change from `own` to `others-shuffled` and applies the rule: a
partially observable actor relies on the others' messages only where its drop is larger than the spread of its
own returns (`own`, evaluation seeds 1-3 and, for a float16 copy, its run's final float32 evaluation) and, as a
fraction of `own`, larger than the largest drop of its matched controls (the fully observable actors of the same
algorithm and training length, where the others can tell an agent nothing new).

"""


README_BEGIN, README_END = "<!-- results table: written by python results.py -->", "<!-- end of results table -->"
DOCS_BEGIN, DOCS_END = "<!-- experiment results: written by python results.py -->", "<!-- end of experiment results -->"
DOCS_PAGES = {"b3c": "docs/b3c_coda.md", "omiga": "docs/omiga_coda.md"}


def algorithm_results(table: dict, family: str, curves: str) -> str:
    """An algorithm's docs page section: the sweep commands, ours beside the paper per case, the cases where the
    direction of the communication gain differs from the paper's, and its learning curves (the figure at curves,
    a path from the repository's root)."""
    suites = [name for name in sweep.SUITES if any(spec.algorithm == family for spec in sweep.suite(name))]
    lines = [
        f"Made with `python sweep.py --suite <suite>` for the suites {', '.join(f'`{n}`' for n in suites)}, then "
        f"`python results.py`; the protocol (1e5 iterations, a tenth of the paper's 1e6; score = mean return of the "
        f"last three evaluations; mean +- sample std over seeds, their number in brackets) and every other table "
        f"are in [RESULTS.md](../RESULTS.md). The paper's values come from its own datasets, 1e6 iterations.",
        "",
        f"| task-dataset | dataset mean | {LABELS[family]} | {LABELS[family + '_coda']} | paper: {LABELS[family]} | "
        f"paper: {LABELS[family + '_coda']} |",
        "|---|---|---|---|---|---|",
    ]
    differ = []
    for (task, dataset), columns in protocol_rows(table).items():
        base, coda = columns.get(family, []), columns.get(f"{family}_coda", [])
        if not base and not coda:
            continue
        paper = PAPER_TABLE_1.get((task, dataset))
        cited = [
            f"{paper[COLUMNS.index(c)][0]:.1f} +- {paper[COLUMNS.index(c)][1]:.1f}" if paper else "-"
            for c in (family, family + "_coda")
        ]
        mean = dataset_mean_of(base + coda, "return_mean")
        lines.append(
            f"| {task} {dataset} | {mean:.1f} | {fmt([r.score for r in base]) or 'not run'} | "
            f"{fmt([r.score for r in coda]) or 'not run'} | {cited[0]} | {cited[1]} |"
        )
        if base and coda and paper:
            ours = np.mean([r.score for r in coda]) - np.mean([r.score for r in base])
            theirs = paper[COLUMNS.index(family + "_coda")][0] - paper[COLUMNS.index(family)][0]
            if np.sign(ours) != np.sign(theirs):
                differ.append(
                    f"{task} {dataset} (ours {ours:+.1f} over {min(len(base), len(coda))} seed(s), "
                    f"the paper's {theirs:+.1f})"
                )
    if len(lines) == 4:  # the header only
        return f"No run of {LABELS[family]} has finished yet.\n"
    lines += [
        "",
        "Where communication's gain (with minus without, mean over seeds) has the other sign than the "
        "paper's: " + ("; ".join(differ) if differ else "none") + ". The case-by-case account is in "
        "[results/analysis.md](../results/analysis.md).",
        "",
        f"![learning curves of {LABELS[family]} and {LABELS[family + '_coda']}](../{curves})",
    ]  # the page is in docs/, the path from the repository's root
    return "\n".join(lines) + "\n"


def readme_table(table: dict, improvement: dict) -> str:
    """The README's results: every case run at the protocol's settings with both variants of an algorithm, each
    score beside the paper's."""
    lines = [
        "| task-dataset | B3C | B3C+CODA | OMIGA | OMIGA+CODA |",
        "|---|---|---|---|---|",
    ]
    for (task, dataset), columns in protocol_rows(table).items():
        paired = [family for family in ("b3c", "omiga") if columns.get(family) and columns.get(f"{family}_coda")]
        if not paired:
            continue
        paper = PAPER_TABLE_1.get((task, dataset))
        cells = []
        for column in ("b3c", "b3c_coda", "omiga", "omiga_coda"):
            ours = fmt([r.score for r in columns[column]]) if column.removesuffix("_coda") in paired else "-"
            cells.append(f"{ours} / {paper[COLUMNS.index(column)][0]:.1f}" if paper else ours)
        lines.append(f"| {task} {dataset} | " + " | ".join(cells) + " |")
    e = improvement.get(("partial", "b3c"))
    if e:
        lines += [
            "",
            f"Under partial observability, over {e['cases']} cases x {e['seeds']} seeds: probability of "
            f"improvement P(B3C+CODA > B3C) = {e['p']:.3f} [95 % CI {e['lo']:.3f}, {e['hi']:.3f}] (rliable); "
            f"B3C+CODA is ahead in {e['pairs'][0]} of the {e['pairs'][2]} same-seed pairs of all partially observable "
            f"B3C cases run, {e['pairs'][1]} tied (within 2 standard errors of evaluation noise).",
        ]
    return "\n".join(lines) + "\n"


def with_block(page: str, text: str, begin: str = README_BEGIN, end: str = README_END, name: str = "README.md") -> str:
    """A page with its generated block, between the markers begin and end, replaced by text."""
    if begin not in page or end not in page:
        raise ValueError(f"{name} lacks the markers {begin} and {end}")
    head, rest = page.split(begin, 1)
    return head + begin + "\n" + text + rest[rest.index(end) :]


@dataclass
class Args:
    """Write RESULTS.md and results/figures/*.png from the run records in results/."""

    reps: int = 2000
    """bootstrap resamples of every 95 % interval (the aggregates, the probability of improvement, the rank
    correlation)"""


if __name__ == "__main__":
    import tyro

    args = tyro.cli(Args)
    root = os.path.dirname(RESULTS)
    try:
        text, table_text, docs = report(reps=args.reps)
        pages = {os.path.join(root, "RESULTS.md"): text}
        with open(os.path.join(root, "README.md")) as f:
            pages[os.path.join(root, "README.md")] = with_block(f.read(), table_text)
        for family, page in DOCS_PAGES.items():
            with open(os.path.join(root, page)) as f:
                pages[os.path.join(root, page)] = with_block(f.read(), docs[family], DOCS_BEGIN, DOCS_END, page)
    except ValueError as error:  # a record that fails the checks: name the file and the row, write nothing
        raise SystemExit(f"error: {error}") from None
    for path, content in pages.items():
        with open(f"{path}.tmp.{os.getpid()}", "w") as f:
            f.write(content)
        os.replace(f"{path}.tmp.{os.getpid()}", path)
    print(
        f"wrote RESULTS.md, the results blocks of README.md, {' and '.join(DOCS_PAGES.values())}, and "
        f"{os.path.join(RESULTS, 'figures')}/"
    )
