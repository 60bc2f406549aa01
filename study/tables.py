"""The tables of RESULTS.md, of the README's results block and of the algorithms' docs pages, as Markdown."""

from collections import Counter, defaultdict

import numpy as np

import suites
from claims import (CONTROL, block_size, blocks, control_reading, interval, on_control_rollout, relative_drop, reliance,
                    rliable_estimates)
from runs import (COLUMNS, FULLY_OBSERVABLE, LABELS, PAPER_TABLE_1, Run, dataset_mean_of, fmt, protocol_rows, row_key,
                  same_rollout)


def protocol() -> str:
    return """## Protocol

- **Iterations:** 1e5 per run, a tenth of the paper's 1e6.
- **Evaluation:** every 1e4 iterations, 32 episodes (predator-prey 100), deterministic actions, seeds
  apart from every dataset rollout.
- **Score of a run:** the mean evaluation return of its last three evaluations (8e4, 9e4, 1e5).
  Normalised score: the score divided by the dataset's mean episode return (the paper's Fig. 4).
- **Hyperparameters:** the paper's Table 2 alpha and M for both variants (`--no-comm` included), OMIGA
  alpha 10; seeds 0, 1, 2; every other setting at the scripts' defaults.
- **The paper's B3C column** is not a run of the paper's: it copies FACMAC+B3C's scores from Kim & Sycara
  (2025), made with B3C's own settings and code (whose README and run script use alpha 1 on every task). Our
  B3C runs at Table 2's alpha, B3C+CODA's, so that within our study the two differ only in communication; our
  B3C and the paper's are different settings (on HalfCheetah, alpha 16 against B3C's own).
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
        "the baseline falls below the data, where the paper places communication's largest gains). The paper's B3C "
        "is Kim & Sycara's (2025), run at B3C's own settings; ours runs at Table 2's alpha, as B3C+CODA does, so the "
        "paper's gain compares two settings, not communication alone:",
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
elsewhere; `python messages.py <actor> --seed <1, 2 or 3>`, which study/sweep.py runs for every new +CODA run); a drop
within that range is evaluation noise. Runs recorded before the fair
ablation have only the output ablations (`-`: not measured); the reruns (`__rerun`) measure them on seed 0 of
those cases. The last column gives the change from `own` to `others-shuffled` and applies the rule: a
partially observable actor relies on the others' messages only where its drop is larger than the spread of its
own returns (`own`, evaluation seeds 1-3 and, for a float16 copy, its run's final float32 evaluation) and, as a
fraction of `own`, larger than the largest drop of its matched controls (the fully observable actors of the same
algorithm and training length, where the others can tell an agent nothing new).

"""


ABLATIONS = ("own", "others-shuffled", "others-mean", "self-only", "output-shuffled", "output-mean")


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
        and relative_drop(r)
        > max(relative_drop(c) for c in any_control if c.args["iterations"] == r.args["iterations"])
    ]
    halves = [abs(r.messages["own"][0] - r.evaluations[-1][1]) for r in rows
              if r.messages.get("actor_dtype") == "float16"]
    lines += [
        "",
        f"Of the {len(verdicts) - verdicts.count('-')} partially observable actors with the fair ablation and a noise "
        f"floor, {sum(v.startswith('yes') for v in verdicts)} rely on the others' messages beyond their noise and "
        f"their matched controls, {sum(v.startswith('no:') for v in verdicts)} do not, and "
        f"{sum(v.startswith('not known') for v in verdicts)} have no matched control yet. The matched controls: "
        + "; ".join(
            f"{LABELS[column]}: {len(lengths)} fully observable actor(s)"
            + (f" ({', '.join(f'{n} at {length} iterations' for length, n in Counter(lengths).items())})"
               if lengths else "")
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
            highest = max(a["beyond_hi"] for a in r.probe["agents"])
            bars[r.args["task"]] = max(bars.get(r.args["task"], -np.inf), highest)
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
        "\nThe runs named `__rerun` (`python study/sweep.py --suite reruns`) train a committed +CODA run's setting and "
        "seed again, with the current code, to keep the final actor that runs recorded before the ablations did "
        "not keep; they are not pooled into Table 1. Their scores beside the committed runs' (each run.json names "
        "the commit of the code it ran), and the mean return of the dataset each saw (another where a CPU with "
        "other kernels rolled it out):\n\n"
        "| rerun | committed score | rerun score | dataset mean, committed / rerun |\n|---|---|---|---|\n"
        + "\n".join(lines)
        + "\n"
    )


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
    """Runs complete per suite of study/sweep.py, and which of its cases (every seed, both variants) are complete."""
    complete = {r.name for r in runs + reruns if r.complete}
    lines = ["| suite | runs complete | cases complete | cases to finish |", "|---|---|---|---|"]
    for name in suites.SUITES:
        cases = defaultdict(list)
        for spec in suites.suite(name):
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
        f"{len(complete)} runs complete in all (reruns included). Suites of `study/sweep.py`:\n\n"
        + "\n".join(lines) + "\n"
    )
    return text + (f"\nUnfinished: {', '.join(partial)}.\n" if partial else "")


def parked_text(parked: list[Run]) -> str:
    """The evaluations so far of each parked run (not scores: a run is scored at its end)."""
    lines = [
        f"- {r.name}: " + ", ".join(f"{e[1]:.1f} at {e[0]:,}" for e in r.evaluations) for r in parked if r.evaluations
    ]
    if not lines:
        return ""
    return (
        "\nParked (`study/sweep.py --park`), to be resumed; evaluation returns so far, at iteration:\n\n"
        + "\n".join(lines)
        + "\n"
    )


DOCS_PAGES = {"b3c": "docs/b3c_coda.md", "omiga": "docs/omiga_coda.md"}


def algorithm_results(table: dict, family: str, curves: str) -> str:
    """An algorithm's docs page section: the sweep commands, ours beside the paper per case, the cases where the
    direction of the communication gain differs from the paper's, and its learning curves (the figure at curves,
    a path from the repository's root)."""
    names = [name for name in suites.SUITES if any(spec.algorithm == family for spec in suites.suite(name))]
    lines = [
        f"Made with `python study/sweep.py --suite <suite>` for the suites {', '.join(f'`{n}`' for n in names)}, then "
        f"`python study/report.py`; the protocol (1e5 iterations, a tenth of the paper's 1e6; score = mean return of "
        f"the "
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


def own_alpha_note(alpha_runs: dict, table_2: dict) -> str:
    """Where our B3C also ran at alpha 1, B3C's own setting, beside its score at Table 2's alpha ('' if nowhere)."""
    cases = []
    for (task, dataset), columns in sorted(alpha_runs.items()):
        b3c, paper_alpha = columns.get("b3c", {}), table_2.get((task, dataset))
        if 1.0 in b3c and paper_alpha in b3c and paper_alpha != 1.0:
            cases.append(f"{task} {dataset} {fmt(b3c[1.0])} at alpha 1, {fmt(b3c[paper_alpha])} at "
                         f"{paper_alpha:g}")
    return (f" Where our B3C also ran at alpha 1, B3C's own setting, on the same seeds (their number in brackets): "
            f"{'; '.join(cases)}." if cases else "")


def readme_table(table: dict, improvement: dict, control: dict | None = None, own_alpha: str = "") -> str:
    """The README's results: every case run at the protocol's settings with both variants of an algorithm, each
    score beside the paper's, then the partial-observability claim and what its control says so far. own_alpha:
    own_alpha_note's sentence."""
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
    lines += ["", "The paper's B3C column is Kim & Sycara's (2025), run at B3C's own settings; ours runs at Table 2's "
              f"alpha, the one B3C+CODA uses ([RESULTS.md](RESULTS.md#protocol)).{own_alpha}"]
    e = improvement.get(("partial", "b3c"))
    if e:
        lines += [
            "",
            f"Under partial observability, over {e['cases']} cases x {e['seeds']} seeds: probability of "
            f"improvement P(B3C+CODA > B3C) = {e['p']:.3f} [95 % CI {e['lo']:.3f}, {e['hi']:.3f}] (rliable); "
            f"B3C+CODA is ahead in {e['pairs'][0]} of the {e['pairs'][2]} same-seed pairs of all partially observable "
            f"B3C cases run, {e['pairs'][1]} tied (within 2 standard errors of evaluation noise).",
        ]
    if control:
        m = control["messages"]
        lines += [
            "",
            "Whether the messages carry that gain, rather than B3C+CODA's bigger actor, the control decides: the same "
            "actor, each agent hearing only itself (`--self-only`). "
            f"Over {control['cases']} cases x {control['seeds']} seeds, "
            f"P(B3C+CODA > control) = {m['p']:.3f} {interval(m['lo'], m['hi'], m['seeds'])}. "
            f"{control_reading(control).removesuffix('.')} "
            "([the control](RESULTS.md#is-it-the-communication-the-control-with-the-same-network)).",
        ]
    return "\n".join(lines) + "\n"


CONTROL_TEXT = """\
The control (`--self-only`, `python study/sweep.py --suite b3c-control`) is B3C+CODA's actor, unchanged but for an
attention mask that keeps only the diagonal: each agent attends only to its own message, so nothing of another agent
reaches it, in training or in evaluation. It has B3C+CODA's network (the message layer, the attention, the layer
norm, the wider policy layer) without communication. If the control scores as B3C+CODA does, B3C+CODA's gain at 1e5
iterations is the network's; if it scores as B3C does, the gain is the messages'. Per case: the scores over seeds
(mean +- std, seeds in brackets), where each seed's B3C and B3C+CODA is the run on the control's rollout if there is
one, as the claim row's block takes them (the committed seed-0 runs of these cases saw another CPU's rollout, so
seed 0 of B3C and B3C+CODA is trained again beside the control, as `__rerun`, and sw-k0's B3C+CODA as `__rerun2`,
its first rerun having seen the swimmer's former axes); seed 0 of B3C, the control and B3C+CODA on one rollout
(`-` until all three are there); how many of the case's B3C+CODA actors rely on the others' messages by
the ablation's rule (the table above); and what the probe finds (agents whose message adds, beyond their own
encoding, more than the control without communication does). Below the partially observable block, any other case
where the control has run (on fully observable hc `mr`, `b3c-full-control`: there the others' messages can carry
nothing an agent does not observe).


"""


def control_table(table: dict, runs: list[Run], reruns: list[Run]) -> str:
    """Per case of the control's block: B3C, the control and B3C+CODA side by side, the seed-0 triple on one
    rollout, the ablation's verdicts and the probe's."""
    coda_actors = [r for r in runs + reruns if r.complete and r.messages and r.column == "b3c_coda" and not r.setting]
    verdict = {r.name: reliance(r, coda_actors) for r in coda_actors}
    probed = [r for r in runs + reruns if r.probe and r.probe.get("agents") and not r.setting]
    bars = probe_bars(probed)
    lines = ["| case | B3C | control | B3C+CODA | seed 0 on one rollout: B3C / control / B3C+CODA | B3C+CODA actors "
             "relying on the others' messages | probe: agents beyond the control's bar |",
             "|---|---|---|---|---|---|---|"]
    beyond = sorted({(t, d) for f, t, d, setting in table
                     if f == "b3c" and not setting and table[(f, t, d, "")].get(CONTROL)
                     and (t, d) not in suites.CONTROL_CASES}, key=lambda case: row_key(*case))
    on_rollout = on_control_rollout(table, reruns)
    for task, dataset in suites.CONTROL_CASES + beyond:  # the partially observable block, then any other case run
        columns = on_rollout.get(("b3c", task, dataset, ""), {})
        base, control, coda = (columns.get(c, []) for c in ("b3c", CONTROL, "b3c_coda"))
        triple = "-"
        control_0 = next((r for r in control if r.seed == 0), None)
        if control_0 is not None:
            found = [next((r for r in columns.get(c, []) if r.seed == 0 and same_rollout(r, control_0)), None)
                     for c in ("b3c", "b3c_coda")]
            if all(found):
                triple = f"{found[0].score:.1f} / {control_0.score:.1f} / {found[1].score:.1f}"
        judged = [verdict[r.name] for r in coda_actors if r.args["task"] == task and r.args["dataset"] == dataset
                  and verdict[r.name] != "-"]
        relies = f"{sum(v.startswith('yes') for v in judged)} of {len(judged)}" if judged else "-"
        if task in FULLY_OBSERVABLE:
            relies = "- (full observability: a control of the ablation)"
        probe = [f"{sum(a['beyond_lo'] > bars[task] for a in r.probe['agents'])} of {len(r.probe['agents'])}"
                 for r in probed if r.column == "b3c_coda" and r.args["task"] == task and r.args["dataset"] == dataset
                 and task in bars]
        lines.append(f"| {task} {dataset} | {fmt([r.score for r in base]) or '-'} | "
                     f"{fmt([r.score for r in control]) or 'not run'} | {fmt([r.score for r in coda]) or '-'} | "
                     f"{triple} | {relies} | {', '.join(probe) or '-'} |")
    return CONTROL_TEXT + "\n".join(lines) + "\n"
