"""Checks the numbers of the study's hand-written prose (results/analysis.md) against results/.

Every number about our runs in that prose carries a tag, an HTML comment right after it that says where it comes
from, e.g. `3012.7<!-- score b3c_coda__hc__mr__0 -->`. The tag is invisible on GitHub; this module recomputes
each tagged value from the run records, rounds it to the digits the prose shows, and names the sentence whose
number no longer holds. A decimal, or an integer of three digits or more, that carries no tag is an error too, so
no number can be copied in by hand. `python study/report.py` runs the check after writing RESULTS.md, and
tests/test_prose.py fails while any sentence is stale.

Tags (RUN is a folder of results/ or results/reruns/; COLUMN one of b3c, b3c_coda, b3c_coda_self, omiga, ...):
    score RUN                  the run's score (mean of its last three evaluations)
    eval RUN ITERATION         one evaluation's mean return
    normalised RUN             score / the dataset's mean return
    gap RUN_A RUN_B            score(A) - score(B)
    peak RUN COLUMN            the largest value of a logged column of metrics.csv (critic_loss, q_data, ...)
    data RUN STATISTIC         the run's dataset: return_mean, return_max, return_min, cv, transitions, episodes
    ablation RUN MESSAGES      the final actor's return under messages.py --messages MESSAGES (own, others-...)
    drop RUN MESSAGES          own - ablation; `drop% RUN MESSAGES` the same in % of own
    mean|std|seeds COLUMN TASK DATASET    over the seeds of results/ at the protocol's settings (std: ddof 1)
    paper|paper-std COLUMN TASK DATASET   the paper's Table 1
    paper-gap FAMILY TASK DATASET         the paper's FAMILY+CODA - FAMILY
    relying | measured         partially observable actors that rely on the others' messages / that are measured
    pairs FAMILY OBSERVABILITY won|lost|tied|all   same-seed same-rollout pairs (RESULTS.md's counts)
    claim ROW p|lo|hi|gain|gain-lo|gain-hi   a probability of improvement of the claims table, its 95 % interval,
                               its mean normalised gain (ROW: b3c-partial, b3c-full, omiga-partial for X+CODA over X;
                               messages for B3C+CODA over the control, network for the control over B3C), read from
                               RESULTS.md, which `python study/report.py` writes from results/ before it runs this check
    fixed                      a number about the protocol or the paper, not our runs (checked by no one)
"""

import argparse
import csv
import functools
import os
import re
import sys

import numpy as np

import claims
from runs import COLUMNS, RESULTS, by_case, read_parked, read_reruns, read_runs
from suites import FULLY_OBSERVABLE, PAPER_TABLE_1, ROOT


ANALYSIS = os.path.join(RESULTS, "analysis.md")
CLAIMS_TABLE = os.path.join(ROOT, "RESULTS.md")
# a `claim` tag's ROW: the start of its row in RESULTS.md's claims table, and the probability of improvement it reads
CLAIM_ROWS = {
    "b3c-partial": ("| Under partial observability communication improves B3C", "X+CODA > X"),
    "b3c-full": ("| With full observability B3C gains little", "X+CODA > X"),
    "omiga-partial": ("| Under partial observability OMIGA gains little", "X+CODA > X"),
    "messages": ("| *Ours:*", "B3C+CODA > control"),
    "network": ("| *Ours:*", "control > B3C"),
}


NUMBER = r"-?\d[\d,]*(?:\.\d+)?"
ESTIMATE = re.compile(rf"P\((?P<of>[^)]*)\) = (?P<p>{NUMBER})(?: \[(?P<lo>{NUMBER}), (?P<hi>{NUMBER})\])?[^;]*?"
                      rf"(?:, mean normalised gain (?P<gain>[+-]?{NUMBER})(?: \[(?P<gain_lo>{NUMBER}), "
                      rf"(?P<gain_hi>{NUMBER})\])?[^;]*?)?(?:;|$)")
TAGGED = re.compile(rf"({NUMBER})( ?%)?<!-- ([^>]*?) -->")
UNTAGGED = re.compile(rf"(?<![\w.\-+])(?<!Sec\. )(?<!Eq\. )(?<!Fig\. ){NUMBER}(?![\w.]|<!--| ?%<!--)")


class Sources:
    """The run records a tag's value is computed from."""

    def __init__(self, root: str, claims_table: str = CLAIMS_TABLE):
        self.claims_table = claims_table
        self.runs = read_runs(root)
        self.reruns = read_reruns(root)
        self.by_name = {r.name: r for r in read_parked(root) + self.runs + self.reruns}
        self.root = root
        self.table = by_case(self.runs)

    def run(self, name: str):
        if name not in self.by_name:
            raise KeyError(f"no run {name!r} in results/ or results/reruns/")
        return self.by_name[name]

    def folder(self, name: str) -> str:
        self.run(name)
        for folder in (os.path.join(self.root, name), os.path.join(self.root, "reruns", name)):
            if os.path.isfile(os.path.join(folder, "metrics.csv")):
                return folder
        return os.path.join(self.root, name, "in_progress")

    def seeds(self, column: str, task: str, dataset: str) -> list[float]:
        family = column.split("_")[0]
        return [r.score for r in self.table.get((family, task, dataset, ""), {}).get(column, [])]

    def value(self, key: str, *args: str) -> float:
        if key == "score":
            return self.run(args[0]).score
        if key == "eval":
            return dict((e[0], e[1]) for e in self.run(args[0]).evaluations)[int(args[1])]
        if key == "normalised":
            return self.run(args[0]).normalised
        if key == "gap":
            return self.run(args[0]).score - self.run(args[1]).score
        if key == "peak":
            with open(os.path.join(self.folder(args[0]), "metrics.csv"), newline="") as f:
                return max(float(row[args[1]]) for row in csv.DictReader(f) if row[args[1]])
        if key == "data":
            return float(self.run(args[0]).dataset[args[1]])
        if key in ("ablation", "drop", "drop%"):
            messages = self.run(args[0]).messages
            own, ablated = messages["own"][0], messages[args[1]][0]
            return {"ablation": ablated, "drop": own - ablated, "drop%": 100 * (own - ablated) / abs(own)}[key]
        if key in ("mean", "std", "seeds"):
            scores = self.seeds(*args)
            if not scores:
                raise KeyError(f"no complete run of {args[0]} on {args[1]} {args[2]} in results/")
            return {"mean": np.mean(scores), "std": np.std(scores, ddof=1) if len(scores) > 1 else float("nan"),
                    "seeds": len(scores)}[key]
        if key == "paper-gap":
            row = PAPER_TABLE_1[(args[1], args[2])]
            return row[COLUMNS.index(f"{args[0]}_coda")][0] - row[COLUMNS.index(args[0])][0]
        if key in ("paper", "paper-std"):
            mean, std = PAPER_TABLE_1[(args[1], args[2])][COLUMNS.index(args[0])]
            return mean if key == "paper" else std
        if key in ("relying", "measured"):
            actors = [r for r in self.runs + self.reruns if r.complete and r.messages and r.column.endswith("_coda")]
            verdicts = [claims.reliance(r, actors) for r in actors if r.args["task"] not in FULLY_OBSERVABLE]
            return sum(v.startswith("yes") for v in verdicts) if key == "relying" else sum(v != "-" for v in verdicts)
        if key == "pairs":
            won, tied, total = claims.pairs_won(self.table, args[0], args[1])
            return {"won": won, "lost": total - won - tied, "tied": tied, "all": total}[args[2]]
        if key == "claim":
            return self.claim(*args)
        raise KeyError(f"unknown tag {key!r} (the tags are listed in study/prose.py)")

    @functools.cached_property
    def claims_lines(self) -> list[str]:
        """RESULTS.md's lines, read at the first `claim` tag."""
        with open(self.claims_table) as f:
            return f.readlines()

    def claim(self, row: str, statistic: str) -> float:
        """One estimate of the claims table in RESULTS.md (see CLAIM_ROWS)."""
        start, of = CLAIM_ROWS[row]
        line = next((line for line in self.claims_lines if line.startswith(start)), None)
        if line is None:
            raise KeyError(f"no claims row starting {start!r} in {self.claims_table}")
        evidence = line.split(" | ")[1]
        estimate = next((m for m in ESTIMATE.finditer(evidence) if m.group("of") == of), None)
        value = estimate and estimate.group(statistic.replace("-", "_"))
        if value is None:
            raise KeyError(f"the row {row!r} gives no {statistic} for P({of}) in {self.claims_table}")
        return float(value)


def sentence_at(text: str, start: int, end: int) -> str:
    """The sentence around text[start:end], without its tags, on one line."""
    before = max(text.rfind(". ", 0, start), text.rfind("\n\n", 0, start), text.rfind("\n- ", 0, start))
    after = min([i for i in (text.find(". ", end), text.find("\n\n", end)) if i >= 0] or [len(text)])
    return " ".join(re.sub(r"<!--.*?-->", "", text[before + 1 : after + 1]).split())


def written_matches(written: str, value: float) -> bool:
    """Whether the number as the prose writes it is the value rounded to the digits shown."""
    digits = len(written.split(".")[1]) if "." in written else 0
    return written.replace(",", "") == f"{value:.{digits}f}"


def check(path: str = ANALYSIS, root: str = RESULTS, claims_table: str = CLAIMS_TABLE) -> list[str]:
    """Every problem with the prose's numbers, one line each: '<file>:<line>: <what> in "<sentence>"'."""
    with open(path) as f:
        text = f.read()
    sources, problems = Sources(root, claims_table), []  # (where in the text, the problem)
    outside_code = re.sub(r"`[^`\n]*`|\]\([^)]*\)|^\|.*$", lambda m: " " * len(m.group(0)), text, flags=re.M)

    def where(match) -> str:
        line = text.count("\n", 0, match.start()) + 1
        return f"{os.path.relpath(path, ROOT)}:{line}: in \"{sentence_at(text, match.start(), match.end())}\""

    for match in TAGGED.finditer(text):
        written, tag = match.group(1), match.group(3).split()
        if tag == ["fixed"]:
            continue
        try:
            value = sources.value(*tag)
        except (KeyError, IndexError, ValueError) as error:
            problems.append((match.start(), f"{where(match)}: the tag <!-- {' '.join(tag)} --> cannot be read "
                                            f"({error})"))
            continue
        if not written_matches(written, value):
            digits = len(written.split(".")[1]) if "." in written else 0
            problems.append((match.start(), f"{where(match)}: it says {written}, results/ give {value:.{digits}f} "
                                            f"(<!-- {' '.join(tag)} -->)"))
    for match in UNTAGGED.finditer(TAGGED.sub(lambda m: " " * len(m.group(0)), outside_code)):
        number = match.group(0).lstrip("-").replace(",", "")
        if "." in number or len(number) >= 3:
            problems.append((match.start(), f"{where(match)}: {match.group(0)} has no tag saying where it comes "
                                            f"from (study/prose.py lists them)"))
    return [problem for _, problem in sorted(problems)]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--prose", default=ANALYSIS, help="the markdown file to check")
    parser.add_argument("--results-dir", default=RESULTS, help="the run records to check it against")
    options = parser.parse_args()
    found = check(options.prose, options.results_dir)
    print("\n".join(found) or f"{os.path.relpath(options.prose, ROOT)}: every number holds")
    sys.exit(1 if found else 0)
