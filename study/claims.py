"""The claims and their verdicts: the blocks of cases x seeds rliable compares, the probability of improvement and
the mean normalised gain with their intervals, same-seed counts with a tie band of evaluation noise, whether an
actor relies on the others' messages, the alpha sweep, the CV correlation, and the verdict rules of the claims
table."""

import logging
from collections import defaultdict

import numpy as np

from runs import (COLUMNS, FULLY_OBSERVABLE, PAPER_TABLE_1, Run, cases_run, dataset_mean_of, group_cases,
                  protocol_rows, same_rollout)
from suites import CONTROL_CASES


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
            out[(observability, family)] = block(table, cases, (family, f"{family}_coda"))
    return out


def block(table: dict, cases: list, columns: tuple) -> tuple[list, dict]:
    """The largest block of cases x seeds (as blocks() chooses it) over which every column has complete runs."""
    seeds = [min(len(table[c][column]) for column in columns) for c in cases]
    n = max(set(seeds), key=lambda k: (k > 1, k * sum(s >= k for s in seeds), k))
    cases = [c for c, s in zip(cases, seeds) if s >= n]
    return cases, {column: np.array([[r.normalised for r in table[c][column][:n]] for c in cases]).T
                   for column in columns}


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


CONTROL = "b3c_coda_self"  # the control: B3C+CODA's actor, each agent attending only to itself (--self-only)


def on_control_rollout(table: dict, reruns: list[Run]) -> dict:
    """The table as the control's block reads it: per case and seed, B3C's and B3C+CODA's committed run, or where
    that run saw another rollout than the control of its seed (another CPU's, or the swimmer's former axes), a
    complete rerun of that seed on the control's rollout, where there is one."""
    out = {}
    for case, columns in table.items():
        controls = {r.seed: r for r in columns.get(CONTROL, [])}
        out[case] = dict(columns)
        for column in ("b3c", "b3c_coda"):
            chosen = []
            for run in columns.get(column, []):
                control = controls.get(run.seed)
                if control is not None and not same_rollout(run, control):
                    run = next((r for r in reruns if r.complete and r.case == case and r.column == column
                                and r.seed == run.seed and same_rollout(r, control)), run)
                chosen.append(run)
            out[case][column] = chosen
    return out


def control_estimates(table: dict, reruns: list[Run], reps: int) -> dict | None:
    """Under partial observability, B3C+CODA against the control with the same network and no message from another
    agent: P(B3C+CODA > control) and P(control > B3C) with their intervals and mean normalised gains, over the
    block of cases where B3C, the control and B3C+CODA all have runs (each seed's on the control's rollout where a
    run there exists, on_control_rollout), and the same-seed pairs of B3C+CODA and the control on one rollout. None
    before a control run is complete."""
    from rliable import metrics

    table = on_control_rollout(table, reruns)
    columns = ("b3c", CONTROL, "b3c_coda")
    run = [c for c in group_cases(table, "b3c", "partial") if all(table[c].get(k) for k in columns)]
    if not run:
        return None
    cases, scores = block(table, run, columns)
    out = {"cases": len(cases), "seeds": scores["b3c"].shape[0], "run": len(run)}
    for key, (x, y) in {"messages": ("b3c_coda", CONTROL), "network": (CONTROL, "b3c")}.items():
        (p,), ((lo,), (hi,)) = rliable_estimates((scores[x], scores[y]), metrics.probability_of_improvement, reps)
        (gain,), ((gain_lo,), (gain_hi,)) = rliable_estimates((scores[x], scores[y]), mean_gain, reps)
        out[key] = {"p": float(p), "lo": float(lo), "hi": float(hi), "gain": float(gain), "gain_lo": float(gain_lo),
                    "gain_hi": float(gain_hi), "seeds": out["seeds"]}
    won = tied = total = 0
    for case in group_cases(table, "b3c", "partial"):
        for control, partner in matched_pairs(table[case].get(CONTROL, []), table[case].get("b3c_coda", [])):
            sign = tie_or_sign(partner.score - control.score, np.hypot(partner.score_se, control.score_se))
            won, tied, total = won + (sign > 0), tied + (sign == 0), total + 1
    out["pairs"] = (won, tied, total)
    return out


def control_reading(e: dict | None) -> str:
    """What the control says, in one sentence, by the intervals: whether the gain is the messages' or the network's."""
    if e is None:
        return ("No control run is complete yet (`python study/sweep.py --suite b3c-control`): the study cannot yet "
                "tell the messages' share of B3C+CODA's gain from the bigger actor's.")
    if e["seeds"] < 2:
        return "The control has one seed per case so far: no interval, and no reading yet."
    messages, network = e["messages"], e["network"]
    coda_above = messages["lo"] > 0.5
    control_above = network["lo"] > 0.5
    if coda_above and not control_above:
        return ("So far the gain is the messages': B3C+CODA scores above the control, which has the same network and "
                "hears no other agent, while the control is not clearly above B3C.")
    if control_above and not coda_above:
        return ("So far the gain is the network's: the control, which hears no other agent, scores above B3C, and "
                "B3C+CODA is not clearly above the control.")
    if coda_above and control_above:
        return ("So far the gain is both's: the control scores above B3C (the network's share), and B3C+CODA above "
                "the control (the messages' share).")
    return ("So far neither share is clear: both intervals, B3C+CODA against the control and the control against B3C, "
            "include 0.5.")


def block_size(e: dict) -> str:
    """A block's cases x seeds, and how many cases were run where the block leaves some out."""
    return f"{e['cases']} x {e['seeds']}" + (f" (of {e['run']} cases run)" if e["run"] > e["cases"] else "")


def interval(lo: float, hi: float, seeds: int) -> str:
    """A 95 % interval; a bootstrap over one seed per case resamples nothing, so it gives none."""
    return f"[{lo:.3f}, {hi:.3f}]" if seeds > 1 else "(one seed: no interval)"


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


def claims(table: dict, improvement: dict, alpha_runs: dict, table_2: dict, correlation: dict | None,
           control: dict | None = None) -> str:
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

    alpha_lines, fig_3_cases = [], []  # Fig. 3's claim needs both variants swept; B3C alone (hc mr) does not count
    for (task, dataset), columns in sorted(alpha_runs.items()):
        b3c, coda = columns.get("b3c", {}), columns.get("b3c_coda", {})
        if 8.0 in b3c and 4.0 in b3c and coda:
            fig_3_cases.append(columns)
            best_alpha = max(coda, key=lambda a: np.mean(coda[a]))
            alpha_lines.append(
                f"{task} {dataset}: B3C {np.mean(b3c[4.0]):.1f} at alpha 4, {np.mean(b3c[8.0]):.1f} at 8; "
                f"B3C+CODA best at alpha {best_alpha:g}"
            )
    seeds_alpha = sorted({len(v) for columns in fig_3_cases for alphas in columns.values() for v in alphas.values()})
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
        control_row(control),
        f"| B3C falls at a high alpha while B3C+CODA stays robust, best at alpha 8 (Sec. 4.3.2, Fig. 3) | "
        f"{'; '.join(alpha_lines) or '-'} | {len(fig_3_cases)} x {'/'.join(map(str, seeds_alpha)) or 0} | "
        f"open: one seed per alpha, no seed-level claim (compare the gaps with the three-seed cases' spread) |",
        f"| The communication gain grows with the CV of the dataset's returns (Sec. 4.3.3, Fig. 5) | "
        f"{correlation_evidence} | "
        f"{correlation_size} (of the paper's 18 datasets) | "
        f"{correlation_verdict} |",
    ]
    rule = (
        "Our own claim (the row marked *ours*) is tested by the same rules; its verdict says supported or not "
        "supported. " + control_reading(control) + "\n\n"
        "Verdicts: an interval claim is reproduced when the 95 % interval excludes the value of no effect (0.5 "
        "for a probability of improvement, 0 for a correlation) on the side the paper finds; where the paper finds "
        "no gain, only an interval inside [0.4, 0.6] ([-0.2, 0.2] for a correlation) supports it, and an interval "
        "that includes the value of no effect but reaches beyond that band is inconclusive. A count claim counts "
        "same-seed pairs on the same rollout of the data, and calls a gap within 2 standard errors of the two "
        "scores' evaluation noise (3 evaluations of 32 episodes each) a tie. Until every case of a claim has run "
        "with the paper's three seeds its verdict is open, with what the cases so far show."
    )
    suites = (
        "The suites of `study/sweep.py` that bring the claims their missing runs: `omiga-full-seeds` the OMIGA count; "
        "`b3c-partial-seeds` B3C under partial observability and Fig. 5; `b3c-full` B3C under full observability; "
        "`omiga-partial` OMIGA under partial observability; all of these and `predator-prey` the 31-of-33 claim."
    )
    return "\n".join(lines) + "\n\n" + rule + "\n\n" + suites + "\n"


def control_row(e: dict | None) -> str:
    """The claims table's row of our own claim: B3C+CODA's gain under partial observability is the messages'."""
    claim = ("*Ours:* under partial observability B3C+CODA's gain comes from the other agents' messages, not from "
             "its bigger actor (the control `--self-only`: the same actor, each agent attending only to itself)")
    if e is None:
        return f"| {claim} | - | 0 | open: no control run yet |"
    m, n, (won, tied, total) = e["messages"], e["network"], e["pairs"]
    evidence = (f"P(B3C+CODA > control) = {m['p']:.3f} {interval(m['lo'], m['hi'], e['seeds'])}, mean normalised "
                f"gain {m['gain']:+.3f} {interval(m['gain_lo'], m['gain_hi'], e['seeds'])}; P(control > B3C) = "
                f"{n['p']:.3f} {interval(n['lo'], n['hi'], e['seeds'])}; B3C+CODA ahead of the control in {won} of "
                f"{total} same-seed, same-rollout pairs, {tied} tied")
    verdict = interval_verdict(dict(m, seeds=e["seeds"]), 0.5, e["run"], len(CONTROL_CASES), True, e["cases"])
    verdict = verdict.replace("not reproduced", "not supported").replace("reproduced", "supported")
    return f"| {claim} | {evidence} | {block_size(e)} | {verdict} |"
