"""The study's prose (results/analysis.md) states no number about our runs that results/ does not give."""

import csv
import os
import shutil

import prose
from conftest import ROOT


def test_every_number_of_the_analysis_holds_against_the_committed_runs():
    assert prose.check() == []


def test_a_changed_score_names_the_sentence_that_no_longer_holds(tmp_path):
    results = tmp_path / "results"
    shutil.copytree(os.path.join(ROOT, "results"), results, ignore=shutil.ignore_patterns("*.pt", "figures"))
    metrics = results / "b3c_coda__hc__mr__1" / "metrics.csv"
    with open(metrics, newline="") as f:
        rows = list(csv.DictReader(f))
    rows[-1]["eval_return_mean"] = str(float(rows[-1]["eval_return_mean"]) + 30.0)  # the score moves by +10
    with open(metrics, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)

    problems = prose.check(prose.ANALYSIS, str(results))

    assert problems and all("it says 2978.7, results/ give 2988.7 (<!-- score b3c_coda__hc__mr__1 -->)" in p
                            for p in problems), problems  # every sentence that cites that score, and only those
    (named,) = [p for p in problems if "B3C+CODA ends at 3012.7 and 2978.7." in p]
    assert named.startswith("results/analysis.md:")


def test_a_number_without_a_tag_or_with_a_wrong_one_is_named(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("On hc `mr` B3C ends at -285.4, two seeds.\n\n"
                    "B3C+CODA ends at 3012.7<!-- score b3c_coda__hc__mr__0 -->, "
                    "B3C at 1.0<!-- score no_such_run -->.\n\n"
                    "Its dataset's mean is 179.2<!-- data b3c__hc__mr__0 return_mean --> (`--alpha 16.0`, "
                    "[docs](docs/x.1.md)); the paper's B3C scores 4602.6<!-- paper b3c hc mr -->.\n")

    problems = prose.check(str(page), os.path.join(ROOT, "results"))

    assert len(problems) == 2, problems
    assert "-285.4 has no tag" in problems[0] and "B3C ends at -285.4, two seeds." in problems[0]
    assert "<!-- score no_such_run --> cannot be read" in problems[1]


def test_a_claim_tag_reads_the_claims_table_and_names_a_stale_interval(tmp_path):
    table = tmp_path / "RESULTS.md"
    table.write_text("| the paper's claim | our evidence | cases x seeds | verdict |\n|---|---|---|---|\n"
                     "| *Ours:* the gain is the messages' | P(B3C+CODA > control) = 0.722 [0.500, 0.944], mean "
                     "normalised gain +0.045 [-0.027, 0.109]; P(control > B3C) = 0.500 [0.250, 0.750]; ahead in 4 "
                     "| 4 x 3 | open |\n")
    page = tmp_path / "page.md"
    page.write_text("B3C+CODA over the control: 0.722<!-- claim messages p --> [0.500<!-- claim messages lo -->, "
                    "0.944<!-- claim messages hi -->], a gain of +0.045<!-- claim messages gain -->.\n\n"
                    "The control over B3C: 0.611<!-- claim network p --> [0.250<!-- claim network lo -->, "
                    "0.750<!-- claim network hi -->].\n\n"
                    "B3C+CODA over B3C: 0.833<!-- claim b3c-partial p -->.\n")

    problems = prose.check(str(page), os.path.join(ROOT, "results"), str(table))

    assert len(problems) == 2, problems
    assert "it says 0.611, results/ give 0.500 (<!-- claim network p -->)" in problems[0]
    assert "The control over B3C: 0.611 [0.250, 0.750]." in problems[0]
    assert "<!-- claim b3c-partial p --> cannot be read" in problems[1] and "no claims row" in problems[1]
