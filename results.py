"""The reproduction report: RESULTS.md and results/figures/*.png, generated from results/ alone.

    python results.py                       # after sweep.py has copied finished runs to results/

Every run folder results/<run>/ holds what the training script wrote: args.md, metrics.csv and
dataset.json, and for a +CODA run messages.json (sweep.py: the score with shuffled and mean messages).
A run's score is the mean evaluation return of its last three evaluations; a run counts once it has
reached its --iterations. Aggregates over tasks use rliable (Agarwal et al. 2021): interquartile mean
(IQM) and mean of normalised scores with 95 % stratified-bootstrap intervals, and the probability of
improvement. The same results/ give the same bytes.
"""

import csv
import json
import logging
import os
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
COLUMNS = ("omiga", "b3c", "omiga_coda", "b3c_coda")
LABELS = {"omiga": "OMIGA", "b3c": "B3C", "omiga_coda": "OMIGA+CODA", "b3c_coda": "B3C+CODA"}
FULLY_OBSERVABLE = ("hop", "ant", "hc")

# The paper's Table 1 (3 seeds, 1e6 iterations, its own datasets): mean and std of OMIGA, B3C (FACMAC+B3C),
# OMIGA+CODA and B3C+CODA, shown beside ours.
PAPER_TABLE_1 = {
    ("hop", "e"): ((1244.9, 424.8), (3619.7, 1.6), (1031.5, 672.4), (3592.8, 25.1)),
    ("hop", "m"): ((975.5, 294.4), (3242.7, 129.1), (1091.2, 51.6), (3253.8, 33.8)),
    ("hop", "mr"): ((840.5, 249.1), (736.8, 469.4), (1622.0, 441.8), (1327.9, 269.0)),
    ("hop", "me"): ((1313.4, 647.2), (3328.0, 369.8), (1430.6, 817.5), (3572.1, 60.9)),
    ("ant", "e"): ((2048.6, 11.8), (2162.8, 46.0), (2052.0, 6.2), (2193.3, 56.3)),
    ("ant", "m"): ((1421.4, 10.1), (1516.5, 14.8), (1414.6, 3.3), (1521.5, 838.1)),
    ("ant", "mr"): ((1085.8, 67.9), (1259.8, 302.4), (1022.3, 54.8), (954.0, 78.1)),
    ("ant", "me"): ((1291.8, 869.0), (2077.6, 194.2), (1894.7, 44.1), (2080.1, 154.1)),
    ("hc", "e"): ((3148.2, 172.5), (5403.5, 169.7), (3674.8, 441.9), (5447.2, 453.3)),
    ("hc", "m"): ((2684.2, 43.8), (4756.6, 56.3), (2544.0, 85.8), (4707.6, 191.6)),
    ("hc", "mr"): ((2339.4, 205.6), (4602.6, 150.2), (2469.0, 164.0), (4798.7, 33.2)),
    ("hc", "me"): ((2809.2, 1021.1), (5413.7, 99.4), (2622.5, 77.6), (5517.5, 45.1)),
    ("hc-k0", "e"): ((1390.1, 5.2), (1396.8, 4.5), (1388.1, 3.6), (1390.8, 13.5)),
    ("hc-k0", "m1"): ((1106.3, 1.1), (1141.6, 18.9), (1119.0, 10.0), (1209.2, 16.0)),
    ("hc-k0", "m2"): ((847.6, 20.0), (1195.0, 51.9), (839.0, 16.2), (1318.6, 54.9)),
    ("hc-k0", "e-m1"): ((1199.5, 14.1), (1307.1, 27.3), (1129.9, 38.6), (1306.4, 70.8)),
    ("hc-k0", "e-m2"): ((1097.9, 19.3), (1230.0, 40.5), (956.9, 63.3), (1330.0, 24.0)),
    ("hc-k0", "m1-m2"): ((1027.3, 11.0), (1210.1, 22.8), (1003.7, 19.3), (1395.0, 13.1)),
    ("hc-k1", "e"): ((3760.8, 5.1), (3760.5, 24.2), (3764.6, 3.9), (3786.9, 41.9)),
    ("hc-k1", "m1"): ((2017.3, 18.1), (2508.1, 55.7), (1999.0, 33.6), (2645.0, 53.8)),
    ("hc-k1", "m2"): ((1196.5, 80.9), (2187.8, 66.7), (1283.2, 13.6), (2338.2, 53.8)),
    ("hc-k1", "e-m1"): ((2112.3, 72.5), (2682.0, 175.4), (2074.2, 69.5), (3762.1, 64.1)),
    ("hc-k1", "e-m2"): ((1088.2, 110.6), (1102.8, 349.8), (1212.1, 46.5), (3320.6, 319.2)),
    ("hc-k1", "m1-m2"): ((1633.5, 48.0), (2222.6, 84.1), (1525.3, 158.0), (2531.1, 37.2)),
    ("sw-k0", "e"): ((430.7, 1.4), (430.3, 2.6), (430.7, 1.8), (432.1, 3.3)),
    ("sw-k0", "m1"): ((288.3, 1.0), (289.5, 1.1), (288.3, 1.1), (289.1, 0.2)),
    ("sw-k0", "m2"): ((142.6, 1.6), (155.3, 1.7), (139.0, 0.7), (138.3, 16.0)),
    ("sw-k0", "e-m1"): ((261.4, 19.2), (297.1, 53.8), (295.1, 2.6), (330.3, 9.2)),
    ("sw-k0", "e-m2"): ((148.2, 3.5), (211.9, 8.4), (149.6, 13.3), (363.8, 37.2)),
    ("sw-k0", "m1-m2"): ((205.8, 20.7), (189.9, 7.7), (209.7, 36.8), (276.6, 3.1)),
    ("pp-0.5", "e"): ((186.1, 61.9), (183.5, 4.5), (192.4, 52.0), (189.1, 56.6)),
    ("pp-0.5", "m"): ((40.9, 9.2), (87.7, 29.1), (43.1, 13.4), (88.6, 32.3)),
    ("pp-0.5", "e-m"): ((91.7, 28.0), (163.4, 83.5), (129.7, 24.1), (183.6, 56.2)),
}


@dataclass
class Run:
    name: str
    column: str  # one of COLUMNS
    args: dict  # args.md, values as written
    evaluations: list  # (iteration, return mean, return std, normalised score)
    dataset: dict  # dataset.json
    messages: dict  # messages.json ({} if absent)

    @property
    def case(self) -> tuple:
        """What seeds are pooled over: algorithm family, task, dataset, and any setting off the defaults."""
        return (self.column.split("_")[0], self.args["task"], self.args["dataset"], self.setting)

    @property
    def setting(self) -> str:
        """'' for the protocol's settings, else the run name's suffix after the seed (e.g. 'alpha8.0')."""
        return self.name.split("__", 4)[4] if self.name.count("__") >= 4 else ""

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
    def normalised(self) -> float:
        return self.score / self.dataset["return_mean"]


def read_args(path: str) -> dict:
    with open(path) as f:
        rows = [line.strip().strip("|").split("|") for line in f if line.startswith("| ") and "---" not in line]
    return {key.strip(): value.strip() for key, value in rows[1:]}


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
            raise ValueError(f"{path}: row {number} is at iteration {iteration}, not after the previous row's {previous}")
        previous = iteration
        if all(v is None for v in values):
            continue
        if any(v is None for v in values):
            raise ValueError(f"{path}: row {number} (iteration {iteration}) has only some of the evaluation columns")
        if len(evaluations) >= len(expected) or iteration != expected[len(evaluations)]:
            where = f"{expected[len(evaluations)]}" if len(evaluations) < len(expected) else "no further iteration"
            raise ValueError(f"{path}: row {number} evaluates at iteration {iteration}, where the protocol "
                             f"(--iterations {iterations}, --eval-every {eval_every}) evaluates at {where}")
        evaluations.append((iteration, *values))
    return evaluations


def read_run(folder: str) -> Run:
    name = os.path.basename(folder)
    column = name.split("__")[0]
    if column not in COLUMNS:
        raise ValueError(f"{folder}: a run name starts with one of {COLUMNS}, not {column!r}")
    args = read_args(os.path.join(folder, "args.md"))
    evaluations = read_metrics(os.path.join(folder, "metrics.csv"), int(args["iterations"]), int(args["eval_every"]))
    with open(os.path.join(folder, "dataset.json")) as f:
        dataset = json.load(f)
    messages = {}
    if os.path.exists(os.path.join(folder, "messages.json")):
        with open(os.path.join(folder, "messages.json")) as f:
            messages = json.load(f)
    return Run(name, column, args, evaluations, dataset, messages)


def read_runs(root: str = RESULTS) -> list[Run]:
    folders = sorted(f for f in os.listdir(root) if os.path.isfile(os.path.join(root, f, "metrics.csv")))
    return [read_run(os.path.join(root, f)) for f in folders]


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
    """mean +- std (seeds); one seed has no std."""
    if not values:
        return ""
    if len(values) == 1:
        return f"{values[0]:.{digits}f} (1)"
    return f"{np.mean(values):.{digits}f} +- {np.std(values):.{digits}f} ({len(values)})"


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
  bit-identical on one machine, not across CPUs with other vector instructions (a rounding difference
  in the policy's forward pass grows through the dynamics), so runs made on two machines can see two
  samples of the same behaviour policies. Each run records its dataset (`dataset.json`) and is
  normalised by its own dataset's mean; a row whose runs saw different rollouts lists each one.
- Each cell: mean +- std over seeds (number of seeds). Mean and max: the dataset's episode returns.
"""


def main_table(table: dict, normalised: bool) -> str:
    cases = sorted([c for c in table if c[3] == ""], key=lambda c: row_key(c[1], c[2]))
    rows = {}
    for family, task, dataset, _ in cases:
        rows.setdefault((task, dataset), {}).update(table[(family, task, dataset, "")])
    # the paper's returns come from its own datasets, whose means are not ours: no paper column when normalised
    header = "| task-dataset | mean / max | " + " | ".join(
        LABELS[c] if normalised else f"{LABELS[c]} | paper" for c in COLUMNS) + " |\n|---|---|" + \
        ("---|" if normalised else "---|---|") * len(COLUMNS) + "\n"
    lines = []
    for (task, dataset), columns in sorted(rows.items(), key=lambda kv: row_key(*kv[0])):
        rollouts = sorted({(round(r.dataset["return_mean"], 1), round(r.dataset["return_max"], 1))
                           for runs in columns.values() for r in runs})  # several: rollouts on different CPUs
        paper = PAPER_TABLE_1.get((task, dataset))
        cells = []
        for i, column in enumerate(COLUMNS):
            runs = columns.get(column, [])
            if normalised:
                cells += [fmt([r.normalised for r in runs], 3)]
            else:
                cells += [fmt([r.score for r in runs]), f"{paper[i][0]:.1f} +- {paper[i][1]:.1f}" if paper else ""]
        mean_max = " or ".join(f"{mean:.1f} / {top:.1f}" for mean, top in rollouts)
        lines.append(f"| {task} {dataset} | {mean_max} | " + " | ".join(cells) + " |")
    return header + "\n".join(lines) + "\n"


def aggregates(table: dict, reps: int) -> str:
    """rliable's IQM and mean of normalised scores per group, and P(X+CODA > X). rliable needs as many seeds in
    every case, so a group takes the largest block of cases x seeds: the seed count n, over the cases where both
    variants have n complete seeds or more, that gives the most scores (the more seeds on a tie)."""
    import warnings

    from rliable import library as rly
    from rliable import metrics

    warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)  # arch, under rliable 1.2
    handlers = logging.root.handlers[:]  # rliable logs through the root logger, which configures it on first use

    groups, pairs = {}, {}
    for observability in ("full", "partial"):
        for family in ("omiga", "b3c"):
            cases = [c for c in sorted(table) if c[0] == family and c[3] == "" and
                     ((c[1] in FULLY_OBSERVABLE) == (observability == "full"))]
            seeds = [min(len(table[c].get(family, [])), len(table[c].get(f"{family}_coda", []))) for c in cases]
            if not any(seeds):
                continue
            n = max(set(seeds) - {0}, key=lambda k: (k * sum(s >= k for s in seeds), k))
            cases = [c for c, s in zip(cases, seeds) if s >= n]
            scores = {column: np.array([[r.normalised for r in table[c][column][:n]] for c in cases]).T
                      for column in (family, f"{family}_coda")}  # (seeds, tasks)
            for column, matrix in scores.items():
                groups[(observability, column)] = (matrix, len(cases))
            pairs[(observability, family)] = (scores[f"{family}_coda"], scores[family], len(cases))
    if not groups:
        return "No case has complete runs of both variants yet.\n"
    aggregate = lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])  # noqa: E731
    lines = ["| observability | algorithm | cases x seeds | IQM [95 % CI] | mean [95 % CI] |", "|---|---|---|---|---|"]
    for (observability, column), (matrix, n_cases) in groups.items():
        np.random.seed(0)  # arch draws some of its resamples from numpy's global generator
        point, interval = rly.get_interval_estimates({column: matrix}, aggregate, reps=reps,
                                                     random_state=np.random.RandomState(0))
        (iqm, mean), ((iqm_lo, mean_lo), (iqm_hi, mean_hi)) = point[column], interval[column]
        lines.append(f"| {observability} | {LABELS[column]} | {n_cases} x {matrix.shape[0]} | "
                     f"{iqm:.3f} [{iqm_lo:.3f}, {iqm_hi:.3f}] | {mean:.3f} [{mean_lo:.3f}, {mean_hi:.3f}] |")
    lines += ["", "| observability | P(X+CODA > X) [95 % CI] | cases x seeds |", "|---|---|---|"]
    for (observability, family), (coda, base, n_cases) in pairs.items():
        np.random.seed(0)
        point, interval = rly.get_interval_estimates({"p": (coda, base)}, metrics.probability_of_improvement,
                                                     reps=reps // 10, random_state=np.random.RandomState(0))
        lines.append(f"| {observability}, X = {LABELS[family]} | {float(point['p']):.3f} "
                     f"[{interval['p'].ravel()[0]:.3f}, {interval['p'].ravel()[1]:.3f}] | {n_cases} x {coda.shape[0]} |")
    logging.root.handlers = handlers
    return "\n".join(lines) + "\n"


def message_table(runs: list[Run]) -> str:
    rows = [r for r in runs if r.complete and r.messages]
    if not rows:
        return "No +CODA run has its message evaluation yet.\n"
    lines = ["| run | own messages | shuffled | mean message |", "|---|---|---|---|"]
    for r in rows:
        m = r.messages
        lines.append(f"| {r.name} | {m['own'][0]:.1f} +- {m['own'][1]:.1f} | {m['shuffled'][0]:.1f} +- "
                     f"{m['shuffled'][1]:.1f} | {m['mean'][0]:.1f} +- {m['mean'][1]:.1f} |")
    return "\n".join(lines) + "\n"


def alpha_sweep(runs: list[Run]) -> dict:
    """(task, dataset) -> column -> alpha -> scores, for every B3C case run off Table 2's alpha. Only the seeds
    the sweep ran count, at Table 2's alpha too, so that every alpha is compared on the same seeds."""
    swept = defaultdict(set)  # (task, dataset, column) -> seeds run at some other alpha
    for r in runs:
        if r.complete and r.setting.startswith("alpha") and r.column in ("b3c", "b3c_coda"):
            swept[(r.args["task"], r.args["dataset"], r.column)].add(r.seed)
    sweep = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    for r in runs:
        task, dataset = r.args["task"], r.args["dataset"]
        if r.complete and r.seed in swept.get((task, dataset, r.column), ()) and \
                (r.setting == "" or r.setting.startswith("alpha")):
            alpha = float(r.setting[5:]) if r.setting else table_2_alpha(task, dataset)
            sweep[(task, dataset)][r.column][alpha].append(r.score)
    return sweep


def alpha_table(sweep: dict) -> str:
    lines = ["| task-dataset | alpha | B3C | B3C+CODA |", "|---|---|---|---|"]
    for (task, dataset), columns in sorted(sweep.items()):
        for alpha in sorted({a for alphas in columns.values() for a in alphas}):
            label = f"{alpha:g}" + (" (Table 2)" if alpha == table_2_alpha(task, dataset) else "")
            lines.append(f"| {task} {dataset} | {label} | " + " | ".join(
                fmt(columns.get(column, {}).get(alpha, [])) for column in ("b3c", "b3c_coda")) + " |")
    return "\n".join(lines) + "\n"


def settings_table(table: dict) -> str:
    """Cases run off the protocol's settings (an alpha sweep, another observation convention)."""
    cases = sorted(c for c in table if c[3] != "")
    if not cases:
        return "None yet.\n"
    lines = ["| algorithm | task-dataset | setting | without comm | with comm |", "|---|---|---|---|---|"]
    for family, task, dataset, setting in cases:
        columns = table[(family, task, dataset, setting)]
        lines.append(f"| {LABELS[family]} | {task} {dataset} | {setting} | {fmt([r.score for r in columns.get(family, [])])} | "
                     f"{fmt([r.score for r in columns.get(family + '_coda', [])])} |")
    return "\n".join(lines) + "\n"


def status(runs: list[Run]) -> str:
    """Runs complete per suite of sweep.py, and which of its cases (every seed, both variants) are complete."""
    import sweep

    complete = {r.name for r in runs if r.complete}
    lines = ["| suite | runs complete | cases complete | cases to finish |", "|---|---|---|---|"]
    for name in ("tier1", "tier2", "tier3"):
        cases = defaultdict(list)
        for spec in sweep.suite(name):
            cases[(LABELS[spec.algorithm], spec.task, spec.dataset)].append(spec.name in complete)
        done = [f"{a} {t} {d}" for (a, t, d), flags in cases.items() if all(flags)]
        to_do = [f"{a} {t} {d} ({sum(flags)}/{len(flags)})" for (a, t, d), flags in cases.items() if not all(flags)]
        runs_done = sum(map(sum, cases.values()))
        lines.append(f"| {name} | {runs_done}/{sum(map(len, cases.values()))} | {', '.join(done) or '-'} | "
                     f"{', '.join(to_do) or '-'} |")
    partial = [f"{r.name} ({r.evaluations[-1][0] if r.evaluations else 0:,} iterations)" for r in runs if not r.complete]
    text = f"{len(complete)} runs complete in all. Suites of `sweep.py`:\n\n" + "\n".join(lines) + "\n"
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


def learning_curves(table: dict, figures: str, plt) -> str:
    cases = sorted(table, key=lambda c: (c[0], row_key(c[1], c[2]), c[3]))
    cols = 3
    fig, axes = plt.subplots((len(cases) + cols - 1) // cols, cols, figsize=(4.2 * cols, 3 * ((len(cases) + cols - 1) // cols)),
                             squeeze=False)
    for ax, case in zip(axes.flat, cases):
        for column, runs in sorted(table[case].items()):
            x = np.array([e[0] for e in runs[0].evaluations])
            y = np.array([[e[1] for e in r.evaluations] for r in runs if len(r.evaluations) == len(x)])
            line, = ax.plot(x, y.mean(0), label=f"{LABELS[column]} ({len(y)})")
            ax.fill_between(x, y.min(0), y.max(0), alpha=0.2, color=line.get_color())
        ax.axhline(dataset_mean_of(sum(table[case].values(), []), "return_mean"), color="k", ls=":", lw=1)
        ax.set_title(" ".join(filter(None, (LABELS[case[0]], *case[1:]))), fontsize=9)
        ax.legend(fontsize=7)
    for ax in axes.flat[len(cases):]:
        ax.axis("off")
    fig.supxlabel("iteration")
    fig.supylabel("evaluation return")
    fig.tight_layout()
    return save(fig, "learning_curves.png", figures)


def figure_4(table: dict, figures: str, plt) -> str:
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, observability in zip(axes, ("full", "partial")):
        cases = [c for c in table if c[3] == "" and ((c[1] in FULLY_OBSERVABLE) == (observability == "full"))]
        means, ratios = [], []
        for column in COLUMNS:
            scores = [np.mean([r.normalised for r in table[c][column]]) for c in cases if table[c].get(column)]
            means.append(np.mean(scores) if scores else 0.0)
            ratios += [dataset_mean_of(table[c][column], "return_max") /
                       dataset_mean_of(table[c][column], "return_mean") for c in cases if table[c].get(column)]
        ax.bar([LABELS[c] for c in COLUMNS], means, color=["tab:blue", "tab:red", "tab:blue", "tab:red"],
               alpha=0.8, hatch=["", "", "//", "//"])
        ax.axhline(1.0, color="k", ls=":", label="dataset mean")
        if ratios:
            ax.axhline(float(np.mean(ratios)), color="g", ls=":", label="dataset max")
        ax.set_title(f"{observability} observability", fontsize=10)
        ax.set_ylabel("normalised score")
        ax.tick_params(axis="x", labelsize=8)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save(fig, "figure4_normalised_scores.png", figures)


def figure_5(table: dict, figures: str, plt) -> tuple[str, str]:
    from scipy.stats import spearmanr

    points = []
    for (family, task, dataset, setting), columns in sorted(table.items()):
        if family == "b3c" and setting == "" and task not in FULLY_OBSERVABLE and task.startswith(("hc", "sw")) \
                and columns.get("b3c") and columns.get("b3c_coda"):
            gain = np.mean([r.normalised for r in columns["b3c_coda"]]) - np.mean([r.normalised for r in columns["b3c"]])
            points.append((dataset_mean_of(columns["b3c"] + columns["b3c_coda"], "cv"), gain, f"{task} {dataset}"))
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for cv, gain, label in points:
        ax.scatter(cv, gain, color="tab:red")
        ax.annotate(label, (cv, gain), fontsize=7)
    ax.axhline(0, color="k", lw=0.5)
    ax.set(xlabel="coefficient of variation of the dataset's returns", ylabel="normalised gain, B3C+CODA - B3C")
    fig.tight_layout()
    cvs, gains = [point[0] for point in points], [point[1] for point in points]
    if len(points) < 3:
        text = f"{len(points)} partially observable MuJoCo datasets have both variants so far; a rank correlation needs 3."
    elif len(set(cvs)) == 1 or len(set(gains)) == 1:
        text = f"The {len(points)} datasets' CVs or gains are all equal, so a rank correlation is undefined."
    else:
        rho, p = spearmanr(cvs, gains)
        text = f"Spearman rank correlation over {len(points)} datasets: {rho:.2f} (p = {p:.2f})."
    return save(fig, "figure5_gain_against_cv.png", figures), text


def figure_3(sweep: dict, figures: str, plt) -> str:
    fig, axes = plt.subplots(1, len(sweep), figsize=(4.5 * len(sweep), 3.2), squeeze=False)
    for ax, ((task, dataset), columns) in zip(axes.flat, sorted(sweep.items())):
        for column, alphas in columns.items():
            xs = sorted(alphas)
            ax.plot(xs, [np.mean(alphas[x]) for x in xs], marker="o", label=LABELS[column])
        ax.set_xscale("log", base=2)
        ax.set(title=f"{task} {dataset}", xlabel="alpha", ylabel="score")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save(fig, "figure3_alpha.png", figures)


def table_2_alpha(task: str, dataset: str) -> float:
    import b3c_coda

    return float(b3c_coda.paper_alpha_m(task, dataset)[0])


# ---------------------------------------------------------------------------------------------------


def report(root: str = RESULTS, reps: int = 5000) -> str:
    """RESULTS.md's text; writes the figures. `reps`: bootstrap resamples of the aggregates' intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = read_runs(root)
    table = by_case(runs)
    figures = os.path.join(root, "figures")
    os.makedirs(figures, exist_ok=True)
    parts = ["# Results\n\n", "Generated by `python results.py` from `results/`; do not edit by hand.\n\n", protocol(),
             "\n## Status\n\n", status(runs)]
    if table:
        parts += ["\n## Table 1: returns\n\n", main_table(table, normalised=False),
                  "\n## Table 1: normalised scores (score / dataset mean)\n\n", main_table(table, normalised=True),
                  "\n## Aggregates (rliable)\n\n", aggregates(table, reps),
                  "\n## What the messages carry\n\n",
                  "Each +CODA run's final actor evaluated with every agent's received messages as trained, shuffled "
                  "across the evaluation environments, or replaced by their mean over them (`--eval-only ... "
                  "--messages shuffled|mean`). A gain that vanishes when the messages are shuffled is a gain from "
                  "communication.\n\n", message_table(runs),
                  "\n## Other settings\n\n", settings_table(table)]
        parts += [f"\n## Figures\n\nLearning curves: mean over seeds, band from the lowest to the highest seed, dotted line at "
                  f"the dataset's mean return.\n\n![learning curves]({learning_curves(table, figures, plt)})\n",
                  f"\n![normalised scores, as the paper's Fig. 4]({figure_4(table, figures, plt)})\n"]
        path, text = figure_5(table, figures, plt)
        parts += [f"\n![communication gain against CV, as the paper's Fig. 5]({path})\n\n{text}\n"]
        sweep = alpha_sweep(runs)
        if sweep:
            parts += ["\n## Score against alpha (the paper's Fig. 3)\n\nB3C's RL coefficient alpha (Eq. 7; a higher alpha "
                      "weighs the critic more against behaviour cloning), on the seeds the sweep ran.\n\n",
                      alpha_table(sweep), f"\n![score against alpha, as the paper's Fig. 3]({figure_3(sweep, figures, plt)})\n"]
        plt.close("all")
    analysis = os.path.join(root, "analysis.md")
    if os.path.exists(analysis):
        with open(analysis) as f:
            parts += ["\n", f.read()]
    return "".join(parts)


@dataclass
class Args:
    """Write RESULTS.md and results/figures/*.png from the run records in results/."""

    reps: int = 5000
    """bootstrap resamples of the aggregates' 95 % intervals"""


if __name__ == "__main__":
    import tyro

    args = tyro.cli(Args)
    try:
        text = report(reps=args.reps)
    except ValueError as error:  # a record that fails the checks: name the file and the row, write nothing
        raise SystemExit(f"error: {error}") from None
    path = os.path.join(os.path.dirname(RESULTS), "RESULTS.md")
    with open(f"{path}.tmp", "w") as f:
        f.write(text)
    os.replace(f"{path}.tmp", path)
    print(f"wrote {path} and {os.path.join(RESULTS, 'figures')}/")
