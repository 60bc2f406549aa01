"""Behaviour of results.py: run scores, the Table 1 layout, rliable aggregates, and byte-identical reports, on
results the test writes."""

import csv
import json
import os
import subprocess
import sys

import pytest

import claims
import report
import runs
import tables



def has_row(text, start, end):
    """A row of the report that starts and ends so, whatever lies between (the mean gain's column)."""
    return any(line.startswith(start) and line.endswith(end) for line in text.splitlines())


def write_run(
    root,
    name,
    task,
    dataset,
    seed,
    returns,
    comm,
    iterations=100_000,
    dataset_mean=1000.0,
    messages=None,
    eval_every=None,
    alpha=None,
    script=None,
    cpu="AMD EPYC",
):
    """A run record as the training scripts and sweep.py write it: run.json, and metrics.csv with a row between
    evaluations, then the evaluation row; by default the returns are the run's evaluations from the first to
    the last."""
    folder = root / name
    folder.mkdir(parents=True)
    eval_every = eval_every or -(-iterations // len(returns))  # the last evaluation is at `iterations`
    script = script or ("omiga_coda.py" if name.startswith("omiga") else "b3c_coda.py")
    args = {
        "task": task,
        "dataset": dataset,
        "comm": comm,
        "seed": seed,
        "iterations": iterations,
        "alpha": alpha,
        "eval_every": eval_every,
        "obs_convention": "raw",
    }
    dataset_card = {
        "episodes": 10,
        "transitions": 100,
        "return_mean": dataset_mean,
        "return_std": 300.0,
        "return_min": 0.0,
        "return_max": 2000.0,
        "cv": 0.3,
        "task": task,
        "dataset": dataset,
    }
    in_effect = {
        "alpha": alpha if alpha is not None else 4.0,
        "alpha_source": "given" if alpha is not None else "paper Table 2",
    }
    (folder / "run.json").write_text(
        json.dumps(
            {
                "script": script,
                "args": args,
                "in_effect": in_effect,
                "dataset": dataset_card,
                "starts": [{"iteration": 0, "cpu": cpu}],
                "finished": True,
            }
        )
    )
    with open(folder / "metrics.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            [
                "iteration",
                "seconds",
                "critic_loss",
                "eval_return_mean",
                "eval_return_std",
                "normalized_score",
                "iterations_per_second",
            ]
        )
        for i, value in enumerate(returns, 1):
            at = min(i * eval_every, iterations)
            writer.writerow([at - eval_every // 2, 1.0, 0.5, "", "", "", 50.0])  # a row without an evaluation
            writer.writerow([at, 2.0, 0.4, value, 10.0, value / dataset_mean, 50.0])
    if messages:
        (folder / "messages.json").write_text(json.dumps(messages))


@pytest.fixture
def study(tmp_path):
    root = tmp_path / "results"
    for seed in range(3):
        write_run(root, f"b3c__hc-k1__e-m2__{seed}", "hc-k1", "e-m2", seed, [500, 900, 1000 + seed, 1100, 1200], False)
        write_run(
            root,
            f"b3c_coda__hc-k1__e-m2__{seed}",
            "hc-k1",
            "e-m2",
            seed,
            [500, 2000, 3000, 3000, 3000 + 30 * seed],
            True,
            messages={"own": [3000.0, 5.0], "others-shuffled": [1500.0, 9.0], "others-mean": [2500.0, 7.0]},
        )
        noise_floor = {"own": [2990.0, 3010.0, 3000.0]}  # the actor's own return on evaluation seeds 1-3
        (root / f"b3c_coda__hc-k1__e-m2__{seed}" / "noise_floor.json").write_text(json.dumps(noise_floor))
        write_run(root, f"b3c__hc-k1__e__{seed}", "hc-k1", "e", seed, [100, 200, 300], False)
        write_run(root, f"b3c_coda__hc-k1__e__{seed}", "hc-k1", "e", seed, [100, 200, 400], True)
    write_run(root, "b3c__hc-k1__m2__0__alpha8.0", "hc-k1", "m2", 0, [1, 2, 3], False, alpha=8.0)
    write_run(root, "b3c_coda__hc-k1__e-m1__0", "hc-k1", "e-m1", 0, [1, 2], True, eval_every=10_000)  # cut off
    return root


def test_score_is_the_mean_of_the_last_three_evaluations(study):
    run = runs.read_run(str(study / "b3c__hc-k1__e-m2__2"))
    assert run.complete and run.score == pytest.approx((1002 + 1100 + 1200) / 3)
    assert run.normalised == pytest.approx(run.score / 1000.0)
    assert run.case == ("b3c", "hc-k1", "e-m2", "") and run.seed == 2
    assert runs.read_run(str(study / "b3c__hc-k1__m2__0__alpha8.0")).setting == "alpha8.0"
    assert not runs.read_run(str(study / "b3c_coda__hc-k1__e-m1__0")).complete


def test_report_tables_and_aggregates(study):
    text, readme, _ = report.report(str(study), reps=100)
    coda = [(3000 + 3000 + 3000 + 30 * s) / 3 for s in range(3)]
    mean, std = sum(coda) / 3, (sum((c - sum(coda) / 3) ** 2 for c in coda) / 2) ** 0.5  # the sample std
    row = next(line for line in text.splitlines() if line.startswith("| hc-k1 e-m2 | 1000.0 / 2000.0 |"))
    assert f"{mean:.1f} +- {std:.1f} (3)" in row and "3320.6 +- 319.2" in row  # ours beside the paper's
    assert has_row(text, "| partial, X = B3C | 1.000 [1.000, 1.000] | ", "| 2 x 3 | 6 of 6 (0) |")  # wins every pair
    assert "| b3c_coda__hc-k1__e-m2__0 | partial | 1100.0 | 2990.0-3010.0 | 3000.0 | 1500.0 | 2500.0 | - | - | - |" \
        in text
    assert "Unfinished: b3c_coda__hc-k1__e-m1__0 (20,000 iterations)" in text
    row = next(line for line in text.splitlines() if line.startswith("| hc-k1 e-m1 |"))  # a cut-off run: not run
    assert row.startswith("| hc-k1 e-m1 | - | not run | 2112.3 +- 72.5 | not run |")
    assert (
        sum(
            line.startswith("| ") and " +- " in line
            for line in text.split("## Table 1: returns")[1].split("## Table 1: normalised")[0].splitlines()
        )
        == 33
    )  # every case of the paper's Table 1
    assert "| tier1 | 6/24 | B3C hc-k1 e-m2 | B3C hc-k1 e-m1 (0/6), " in text  # per-suite progress
    assert "| tier2 | 6/24 | B3C hc-k1 e | B3C hc e (0/6), " in text
    assert "| B3C | hc-k1 m2 | alpha8.0 |" in text
    claims = text.split("## The paper's claims")[1].split("## Protocol")[0]
    # mean normalised gain, by hand: e-m2 (3000 + 10 s) / 1000 - (1100 + s / 3) / 1000 over s = 0, 1, 2 is 1.90967;
    # e (700 - 600) / 3 / 1000 = 0.03333; their mean 0.9715
    assert (
        "| Under partial observability communication improves B3C (Sec. 4.2, 4.3.1, Fig. 4) | P(X+CODA > X) = 1.000 "
        "[1.000, 1.000], mean normalised gain +0.972 [0.968, 0.976]; X+CODA ahead in 6 of 6 same-seed pairs, 0 tied "
        "| 2 x 3 | open: 2 of 21 cases run; so far "
        "reproduced (a clear gain) |" in claims
    )
    assert (
        f"| hc-k1 e-m2 | {(3300 + 1) / 3:.1f} +- 0.3 (3) / 1102.8 | {mean:.1f} +- {std:.1f} (3) / 3320.6 | - / 1088.2 "
        "| - / 1212.1 |" in readme  # each score beside the paper's; OMIGA not run with both variants
    )
    assert "is ahead in 6 of the 6 same-seed pairs" in readme
    for figure in (
        "learning_curves.png",
        "figure4_normalised_scores.png",
        "figure5_gain_against_cv.png",
        "figure3_alpha.png",
    ):
        assert f"(results/figures/{figure})" in text and (study / "figures" / figure).exists()


def test_a_rerun_is_reported_beside_its_run_and_not_pooled(study):
    """A rerun (results/reruns/) of seed 0 with the fair ablations: its own row in the message table and its score
    beside the committed run's, while Table 1 keeps the three committed seeds."""
    before, _, _ = report.report(str(study), reps=100)
    write_run(
        study / "reruns",
        "b3c_coda__hc-k1__e-m2__0__rerun",
        "hc-k1",
        "e-m2",
        0,
        [500, 2000, 2900, 2900, 2900],
        True,
        messages={
            "own": [2900.0, 5.0],
            "others-shuffled": [2800.0, 9.0],
            "others-mean": [2850.0, 7.0],
            "self-only": [1000.0, 3.0],
        },
    )
    text, _, _ = report.report(str(study), reps=100)

    def table_1(t):
        return t.split("## Table 1: returns")[1].split("## Aggregates")[0]

    assert table_1(text) == table_1(before)
    assert "| b3c_coda__hc-k1__e-m2__0__rerun | partial | 1100.0 | - | 2900.0 | 2800.0 | 2850.0 | 1000.0 | - | - |" \
        in text
    assert "| b3c_coda__hc-k1__e-m2__0__rerun | 3000.0 | 2900.0 |" in text
    assert "| reruns | 1/10 |" in text


def test_a_parked_run_shows_its_evaluations_so_far_and_no_score(study):
    write_run(
        study / "b3c__hc-k1__e-m2__0__iterations1000000",
        "in_progress",
        "hc-k1",
        "e-m2",
        0,
        [1500.0, 1600.0],
        False,
        iterations=1_000_000,
        eval_every=50_000,
    )
    text, _, _ = report.report(str(study), reps=100)
    assert "- b3c__hc-k1__e-m2__0__iterations1000000: 1500.0 at 50,000, 1600.0 at 100,000" in text
    assert "No 1e6 run has finished yet" in text and "| headline-1e6 | 0/3 |" in text
    # drawn beside the case's 1e5 runs as far as it went
    assert (
        "Dashed: a parked 1e6 run's evaluations so far; dotted: the same case at 1e5; a paler line is a rerun." in text
    )
    assert "(results/figures/long_runs.png)" in text and (study / "figures" / "long_runs.png").exists()
    assert (
        "| b3c__hc-k1__e-m2__0__iterations1000000 | AMD EPYC | 1000.0 / 2000.0 | unfinished: 1600.0 at 100,000 |"
        in text
    )


def test_the_1e6_runs_name_the_rollout_each_trained_on(study):
    returns = [1000.0 + 100 * i for i in range(20)]
    write_run(
        study / "b3c__hc-k1__e-m2__0__iterations1000000",
        "in_progress",
        "hc-k1",
        "e-m2",
        0,
        [1500.0],
        False,
        iterations=1_000_000,
        eval_every=50_000,
        dataset_mean=1010.0,
    )
    write_run(
        study,
        "b3c_coda__hc-k1__e-m2__0__iterations1000000",
        "hc-k1",
        "e-m2",
        0,
        returns,
        True,
        iterations=1_000_000,
        eval_every=50_000,
        cpu="Intel Xeon",
    )
    write_run(
        study / "reruns" / "b3c_coda__hc-k1__e-m2__0__iterations1000000__rerun",
        "in_progress",
        "hc-k1",
        "e-m2",
        0,
        [1400.0, 1450.0],
        True,
        iterations=1_000_000,
        eval_every=50_000,
        dataset_mean=1010.0,
    )
    text, _, _ = report.report(str(study), reps=100)
    section = text.split("## The paper's protocol: 1e6 iterations")[1].split("\n## ")[0]
    assert "No 1e6 run has finished yet" not in section
    assert "Solid: 1e6 iterations, evaluated every 5e4; dashed: a parked 1e6 run's evaluations so far" in section
    assert (
        "| b3c__hc-k1__e-m2__0__iterations1000000 | AMD EPYC | 1010.0 / 2000.0 | unfinished: 1500.0 at 50,000 |\n"
        "| b3c_coda__hc-k1__e-m2__0__iterations1000000 | Intel Xeon | 1000.0 / 2000.0 | 2800.0 |\n"
        "| b3c_coda__hc-k1__e-m2__0__iterations1000000__rerun | AMD EPYC | 1010.0 / 2000.0 | unfinished: 1450.0 at "
        "100,000 |"
    ) in section
    assert "- b3c_coda__hc-k1__e-m2__0__iterations1000000__rerun: 1400.0 at 50,000, 1450.0 at 100,000" in text


def test_runs_on_different_rollouts_are_not_set_side_by_side_as_a_pair(study):
    """A +CODA run whose same-seed run without communication trained on another CPU's rollout: the message table
    gives it no X, and the other-settings row names both datasets' means."""
    write_run(
        study,
        "b3c__hc-k1__e-m2__0__iterations1000000",
        "hc-k1",
        "e-m2",
        0,
        [1000.0] * 20,
        False,
        iterations=1_000_000,
        eval_every=50_000,
        dataset_mean=1010.0,
    )
    write_run(
        study,
        "b3c_coda__hc-k1__e-m2__0__iterations1000000",
        "hc-k1",
        "e-m2",
        0,
        [2000.0] * 20,
        True,
        iterations=1_000_000,
        eval_every=50_000,
        messages={"own": [2000.0, 5.0]},
    )
    write_run(
        study / "reruns",
        "b3c_coda__hc-k1__e-m2__0__iterations1000000__rerun",
        "hc-k1",
        "e-m2",
        0,
        [3000.0] * 20,
        True,
        iterations=1_000_000,
        eval_every=50_000,
        dataset_mean=1010.0,
        messages={"own": [3000.0, 5.0]},
    )
    text, _, _ = report.report(str(study), reps=100)
    assert "| b3c_coda__hc-k1__e-m2__0__iterations1000000 | partial | - | - | 2000.0 |" in text
    assert "| b3c_coda__hc-k1__e-m2__0__iterations1000000__rerun | partial | 1000.0 | - | 3000.0 |" in text
    assert "| B3C | hc-k1 e-m2 | iterations1000000 | 1000.0 (1) | 2000.0 (1) | 1010.0 / 1000.0 |" in text


def test_one_seed_per_case_gives_no_interval(tmp_path):
    """A stratified bootstrap over one run per case resamples nothing; its 'interval' is not shown as one."""
    for task in ("hc-k1", "sw-k0"):
        write_run(tmp_path, f"b3c__{task}__e-m2__0", task, "e-m2", 0, [100, 200, 300], False)
        write_run(tmp_path, f"b3c_coda__{task}__e-m2__0", task, "e-m2", 0, [100, 200, 400], True)
    table = runs.by_case(runs.read_runs(str(tmp_path)))
    text = tables.aggregates(table, 100, claims.improvements(table, 100))
    assert "| partial | B3C+CODA | 2 x 1 | 0.233 (one seed: no interval) | 0.233 (one seed: no interval) |" in text
    assert has_row(text, "| partial, X = B3C | 1.000 (one seed: no interval) | ", "| 2 x 1 | 2 of 2 (0) |")


def test_aggregates_take_the_largest_block_of_cases_by_seeds(study):
    """A case with one seed of each variant must not cut the other cases down to one seed each."""
    write_run(study, "b3c__sw-k0__e-m2__0", "sw-k0", "e-m2", 0, [100, 200, 300], False)
    write_run(study, "b3c_coda__sw-k0__e-m2__0", "sw-k0", "e-m2", 0, [100, 200, 50], True)
    text, _, _ = report.report(str(study), reps=100)
    assert "| partial | B3C+CODA | 2 x 3 (of 3 cases run) |" in text  # 2 cases x 3 seeds hold more scores than 3 x 1
    # sw-k0, where CODA loses, left out of the interval, not of the pairs
    assert has_row(text, "| partial, X = B3C | 1.000 [1.000, 1.000] | ", "| 2 x 3 (of 3 cases run) | 6 of 7 (0) |")
    assert "a rank correlation needs 3 with CVs and gains that are not all equal" in text  # every CV here is 0.3


def test_a_row_whose_runs_saw_different_rollouts_lists_each_dataset(study):
    """Seed 3 trained on a rebuild of the dataset (another CPU): the row names both datasets, and the run is
    normalised by its own dataset's mean."""
    write_run(study, "b3c__hc-k1__e__3", "hc-k1", "e", 3, [100, 200, 300], False, dataset_mean=800.0)
    text, _, _ = report.report(str(study), reps=100)
    assert any(line.startswith("| hc-k1 e | 800.0 / 2000.0 or 1000.0 / 2000.0 |") for line in text.splitlines())
    assert any(line.startswith("| hc-k1 e-m2 | 1000.0 / 2000.0 |") for line in text.splitlines())
    assert runs.read_run(str(study / "b3c__hc-k1__e__3")).normalised == pytest.approx(200 / 800)


def test_a_rerun_stands_beside_its_committed_run_with_both_datasets(study):
    """A rerun on another CPU's rollout: its row gives both scores and both datasets' means; it is not pooled."""
    write_run(
        study / "reruns",
        "b3c_coda__hc-k1__e-m2__0__rerun",
        "hc-k1",
        "e-m2",
        0,
        [3300, 3300, 3300],
        True,
        dataset_mean=1012.5,
    )
    text, _, _ = report.report(str(study), reps=100)
    assert "| b3c_coda__hc-k1__e-m2__0__rerun | 3000.0 | 3300.0 | 1000.0 / 1012.5 |" in text
    assert "| hc-k1 e-m2 | 1000.0 / 2000.0 |" in text and "| 3010.0 +- 10.0 (3) |" in text  # Table 1 without it


def test_the_omiga_count_claim_reads_the_papers_table_the_same_way_and_waits_for_three_seeds(tmp_path):
    """OMIGA+CODA ahead on all 12 fully observable cases, one seed each: the paper's own Table 1, read by sign, is
    ahead in 7 and behind in 5; the signs agree where the paper's gain is positive; one seed leaves it open."""
    for task in ("hop", "ant", "hc"):
        for dataset in ("e", "m", "mr", "me"):
            write_run(tmp_path, f"omiga__{task}__{dataset}__0", task, dataset, 0, [100, 200, 300], False)
            write_run(tmp_path, f"omiga_coda__{task}__{dataset}__0", task, dataset, 0, [100, 200, 400], True)
    text, _, _ = report.report(str(tmp_path), reps=100)
    assert (
        "| ahead in 12, behind in 0, tied in 0 of 12 cases (mean gap over the same-seed, same-rollout pairs; a tie "
        "within 2 standard errors); the paper's Table 1 read by sign: ahead in 7, behind in 5; ours agrees with the "
        "paper's sign in 7 of the 12 | 12 x 1 | open: 12 of the 12 cases have fewer than the paper's three seeds |"
        in text
    )


def test_a_count_calls_a_gap_within_the_evaluation_noise_a_tie_and_pairs_only_matched_seeds(tmp_path):
    """Evaluations of 32 episodes with std 10: a score's standard error is 1.02, a gap's 1.44, so a gap of 2 is a
    tie and one of 100 is not; a +CODA seed whose baseline seed trained on another rollout pairs with nothing."""
    for task, gain in (("hop", 2), ("ant", 100), ("hc", -100)):
        for dataset in ("e", "m", "mr", "me"):
            write_run(tmp_path, f"omiga__{task}__{dataset}__0", task, dataset, 0, [100, 200, 300], False)
            write_run(tmp_path, f"omiga_coda__{task}__{dataset}__0", task, dataset, 0, [100, 200, 300 + gain], True)
            write_run(
                tmp_path, f"omiga_coda__{task}__{dataset}__1", task, dataset, 1, [9000] * 3, True, dataset_mean=999.0
            )  # no baseline on its rollout: left out of the count
    text, _, _ = report.report(str(tmp_path), reps=100)
    assert "| ahead in 4, behind in 4, tied in 4 of 12 cases" in text
    assert claims.tie_or_sign(2.0, 1.44) == 0 and claims.tie_or_sign(-3.0, 1.44) == -1


def test_the_same_results_give_the_same_bytes(study):
    first = report.report(str(study), reps=100)
    figures = {name: (study / "figures" / name).read_bytes() for name in os.listdir(study / "figures")}
    assert report.report(str(study), reps=100) == first
    assert figures == {name: (study / "figures" / name).read_bytes() for name in os.listdir(study / "figures")}


def test_a_copy_is_read_as_its_own_algorithm_and_a_non_script_is_refused(tmp_path):
    write_run(tmp_path, "my_b3c__hc__e__0", "hc", "e", 0, [1, 2, 3], False, script="my_b3c.py")
    (run,) = runs.read_runs(str(tmp_path))
    assert (run.family, run.column, run.case[0]) == ("my_b3c", "my_b3c", "my_b3c")
    write_run(tmp_path, "odd__hc__e__0", "hc", "e", 0, [1, 2, 3], False, script="../odd")
    with pytest.raises(ValueError, match="written by '../odd', not by a training script"):
        runs.read_runs(str(tmp_path))


def test_the_readme_results_table_is_what_results_holds():
    """The README's results block is study/report.py's, from the committed results/ (the table; its last line, the
    probability of improvement, needs the bootstrap and is checked by the report's own test)."""
    committed = runs.read_runs()
    table = runs.by_case(committed)
    with open(os.path.join(os.path.dirname(runs.RESULTS), "README.md")) as f:
        block = f.read().split(report.README_BEGIN)[1].split(report.README_END)[0]
    expected = tables.readme_table(table, {}, own_alpha=tables.own_alpha_note(*claims.alpha_sweep(committed)))
    assert block.startswith("\n" + expected) and "probability of improvement P(B3C+CODA > B3C)" in block


def test_each_algorithm_page_shows_what_results_holds():
    """docs/b3c_coda.md and docs/omiga_coda.md end in results.py's section, from the committed results/."""
    table = runs.by_case(runs.read_runs())
    for family, page in tables.DOCS_PAGES.items():
        with open(os.path.join(os.path.dirname(runs.RESULTS), page)) as f:
            block = f.read().split(report.DOCS_BEGIN)[1].split(report.DOCS_END)[0]
        assert block == "\n" + tables.algorithm_results(table, family, f"results/figures/learning_curves_{family}.png")
        assert "| hc-k1 e |" in block  # both algorithms have run it


def test_the_report_runs_without_torch_or_mujoco(study):
    """The report reads records only: it never imports the training code, torch or MuJoCo."""
    code = (
        f"import sys; sys.path.insert(0, {os.path.join(os.path.dirname(runs.RESULTS), 'study')!r}); import report; "
        f"report.report({str(study)!r}, reps=50); "
        "print(sorted(m for m in ('torch', 'mujoco', 'gymnasium', 'b3c_coda', 'omiga_coda', 'envs', 'data') "
        "if m in sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0 and result.stdout.strip() == "[]", result.stdout + result.stderr


def test_the_alpha_sweep_compares_every_alpha_on_the_seeds_it_ran(study):
    """Seeds 0 and 1 ran at Table 2's alpha (4 on hc-k1 m2), only seed 0 at alpha 8: the Table 2 cell is seed 0's."""
    write_run(study, "b3c__hc-k1__m2__0", "hc-k1", "m2", 0, [10, 20, 30], False)
    write_run(study, "b3c__hc-k1__m2__1", "hc-k1", "m2", 1, [100, 200, 300], False)
    text, _, _ = report.report(str(study), reps=100)
    assert "| hc-k1 m2 | 4 (Table 2) | 20.0 (1) |  |" in text
    assert "| hc-k1 m2 | 8 | 2.0 (1) |  |" in text
    assert "best at alpha 8 (Sec. 4.3.2, Fig. 3) | - | 0 x 0 |" in text  # B3C swept alone is no case of Fig. 3's claim


def test_the_readme_sets_b3c_at_its_own_alpha_beside_table_2s_only_where_they_differ():
    alpha_runs = {("hc", "mr"): {"b3c": {1.0: [3200.0], 16.0: [-285.0]}, "b3c_coda": {}},
                  ("hc-k0", "m1-m2"): {"b3c": {1.0: [868.0], 2.0: [920.0]}}}
    table_2 = {("hc", "mr"): 16.0, ("hc-k0", "m1-m2"): 1.0}
    note = tables.own_alpha_note(alpha_runs, table_2)
    assert note.endswith(": hc mr 3200.0 (1) at alpha 1, -285.0 (1) at 16.") and "hc-k0" not in note
    assert tables.own_alpha_note({("hc-k0", "m1-m2"): alpha_runs[("hc-k0", "m1-m2")]}, table_2) == ""


def test_cases_with_one_seed_do_not_take_the_interval_from_cases_with_three(study):
    """Seven one-seed cases have more scores than two three-seed cases, but give no interval: the aggregate keeps
    the three-seed block, says how many cases it leaves out, and the claim stays open on the cases run."""
    for task, dataset in [("hc-k0", d) for d in ("e", "m1", "m2", "e-m1", "e-m2")] + [("sw-k0", "e"), ("sw-k0", "m1")]:
        write_run(study, f"b3c__{task}__{dataset}__0", task, dataset, 0, [100, 200, 300], False)
        write_run(study, f"b3c_coda__{task}__{dataset}__0", task, dataset, 0, [100, 200, 400], True)
    table = runs.by_case(runs.read_runs(str(study)))
    improvement = claims.improvements(table, 100)
    text = tables.aggregates(table, 100, improvement)
    assert has_row(text, "| partial, X = B3C | 1.000 [1.000, 1.000] | ", "| 2 x 3 (of 9 cases run) | 13 of 13 (0) |")
    text, _, _ = report.report(str(study), reps=100)
    assert (
        "same-seed pairs, 0 tied | 2 x 3 (of 9 cases run) | open: 9 of 21 cases run; so far reproduced (a clear gain) |"
        in text
    )


def test_interval_verdict_names_what_the_interval_measures():
    # a probability of improvement against 0.5, a rank correlation against 0
    assert claims.interval_verdict({"lo": 0.6, "hi": 0.9}, 0.5, 3, 3, True) == "reproduced (a clear gain)"
    assert claims.interval_verdict({"lo": 0.1, "hi": 0.4}, 0.5, 3, 3, False) == "not reproduced (a clear loss)"
    assert claims.interval_verdict({"lo": 0.42, "hi": 0.58}, 0.5, 3, 3, False) == (
        "reproduced (no gain: the interval lies inside [0.4, 0.6])"
    )
    wide = "inconclusive (the interval includes 0.5 and reaches beyond [0.4, 0.6])"
    assert claims.interval_verdict({"lo": 0.3, "hi": 0.7}, 0.5, 3, 3, False) == wide  # underpowered, not "no gain"
    assert claims.interval_verdict({"lo": 0.0, "hi": 1.0}, 0.5, 3, 3, True) == wide
    correlation = {"lo": 0.02, "hi": 0.96}
    assert (
        claims.interval_verdict(correlation, 0.0, 12, 18, True, effect="correlation")
        == "open: 12 of 18 cases run; so far reproduced (a clear positive correlation)"
    )
    assert (
        claims.interval_verdict({"lo": -0.3, "hi": 0.8}, 0.0, 18, 18, True, effect="correlation")
        == "inconclusive (the interval includes 0 and reaches beyond [-0.2, 0.2])"
    )
    assert (
        claims.interval_verdict({"lo": -0.1, "hi": 0.15}, 0.0, 18, 18, True, effect="correlation")
        == "not reproduced (no correlation: the interval lies inside [-0.2, 0.2])"
    )
    # every case run, but not every case on the paper's three seeds: still open
    assert (
        claims.interval_verdict({"lo": -0.3, "hi": 0.8}, 0.0, 18, 18, True, effect="correlation", few_seeds=12)
        == "open: 12 of the 18 cases have fewer than the paper's three seeds; "
        "so far inconclusive (the interval includes 0 and reaches beyond [-0.2, 0.2])"
    )


def test_a_committed_probe_is_a_row_of_the_message_section_judged_against_its_tasks_control(tmp_path):
    write_run(tmp_path, "b3c__hc-k0__e__0", "hc-k0", "e", 0, [100, 200, 300], False)
    write_run(tmp_path, "b3c_coda__hc-k0__e__0", "hc-k0", "e", 0, [100, 200, 300], True)
    write_run(tmp_path, "b3c_coda__hc-k1__e__0", "hc-k1", "e", 0, [100, 200, 300], True)

    def agent(beyond_lo, beyond_hi):
        return {"r2_obs": 0.4, "r2_obs_and_message": 0.7, "difference": 0.3, "lo": 0.25, "hi": 0.35,
                "r2_obs_and_own_encoding": 0.75, "r2_all": 0.76, "beyond_own_encoding": 0.01,
                "beyond_lo": beyond_lo, "beyond_hi": beyond_hi}

    # the control's agents gain up to +0.005 from more features of o^i alone: an agent at +0.004 is above 0 only
    control = [agent(0.001, 0.002), agent(0.002, 0.005)]
    coda = [agent(-0.01, 0.03), agent(0.004, 0.02), agent(0.006, 0.02)]
    (tmp_path / "b3c__hc-k0__e__0" / "probe.json").write_text(json.dumps({"agents": control}))
    (tmp_path / "b3c_coda__hc-k0__e__0" / "probe.json").write_text(json.dumps({"agents": coda}))
    (tmp_path / "b3c_coda__hc-k1__e__0" / "probe.json").write_text(json.dumps({"agents": coda}))
    text, _, _ = report.report(str(tmp_path), reps=50)
    row = "| 0.400 | 0.700 | +0.300 [+0.250] | 0.750 | 0.760 | +0.010 [-0.010] | 2 of 3 |"
    assert f"| b3c_coda__hc-k0__e__0 {row} 1 of 3 |" in text
    assert f"| b3c_coda__hc-k1__e__0 {row} no control on this task |" in text
    assert "| b3c__hc-k0__e__0 | 0.400 | 0.700 | +0.300 [+0.250] | 0.750 | 0.760 | +0.010 [+0.001] | 2 of 2 | " \
           "(the control) |" in text
    assert "(hc-k0: +0.005)" in text


def test_an_ablation_drop_counts_as_reliance_only_beyond_its_noise_and_its_matched_controls(tmp_path):
    def actor(name, task, own, shuffled, floor, iterations=100_000, dtype=None, final=None):
        messages = {"own": [own, 5.0], "others-shuffled": [shuffled, 5.0]} | ({"actor_dtype": dtype} if dtype else {})
        write_run(tmp_path, name, task, "e", 0, [own, own, final or own], True, iterations=iterations,
                  messages=messages)
        (tmp_path / name / "noise_floor.json").write_text(json.dumps({"own": floor}))
        return runs.read_run(str(tmp_path / name))

    control = actor("b3c_coda__hc__e__0", "hc", 3000.0, 2850.0, [2990.0, 3010.0, 3005.0])  # a 5 % drop
    relies = actor("b3c_coda__hc-k1__e__0", "hc-k1", 3000.0, 2700.0, [2980.0, 3000.0, 3020.0])  # 10 %, spread 40
    like_control = actor("b3c_coda__hc-k0__e__0", "hc-k0", 1000.0, 960.0, [995.0, 1000.0, 1005.0])  # 4 %
    noisy = actor("b3c_coda__hc-k1__m1__0", "hc-k1", 3000.0, 2700.0, [2650.0, 3100.0, 3000.0])  # spread 450
    # a float16 copy whose own return is 400 off its run's float32 evaluation: that is noise too
    half = actor("b3c_coda__hc-k1__m2__0", "hc-k1", 3000.0, 2700.0, [3000.0, 3010.0, 3020.0], dtype="float16",
                 final=3400.0)
    longer = actor("b3c_coda__hc-k1__e-m2__0", "hc-k1", 3000.0, 2000.0, [2990.0, 3000.0, 3010.0],
                   iterations=200_000)
    actors = [control, relies, like_control, noisy, half, longer]
    assert claims.reliance(control, actors) == "control: -5 %"
    assert claims.reliance(relies, actors).startswith(
        "yes: -10 %, beyond its noise and the controls' largest drop (5 %)")
    assert claims.reliance(like_control, actors) == "no: -4 %, not beyond the controls' largest drop (5 %)"
    assert claims.reliance(noisy, actors) == "no: -10 %, within its noise"
    assert claims.reliance(half, actors) == "no: -10 %, within its noise"
    assert claims.reliance(longer, actors) == "not known: -33 %, beyond its noise; no matched control yet"


def write_control(root, task, dataset, seed, returns):
    """A control run (--self-only) as b3c_coda.py writes it: comm and self_only both true."""
    name = f"b3c_coda_self__{task}__{dataset}__{seed}"
    write_run(root, name, task, dataset, seed, returns, True)
    record = json.loads((root / name / "run.json").read_text())
    record["args"]["self_only"] = True
    (root / name / "run.json").write_text(json.dumps(record))


@pytest.mark.parametrize("control_scores, reading", [
    (100.0, "So far the gain is the messages'"),  # the control scores as B3C does
    (300.0, "So far the gain is the network's"),  # the control scores as B3C+CODA does
])
def test_the_control_row_reads_whose_gain_it_is(tmp_path, control_scores, reading):
    for task, dataset in (("hc-k1", "e"), ("hc-k1", "e-m1")):
        for seed in (0, 1, 2):
            write_run(tmp_path, f"b3c__{task}__{dataset}__{seed}", task, dataset, seed, [100.0 + seed] * 3, False)
            write_run(tmp_path, f"b3c_coda__{task}__{dataset}__{seed}", task, dataset, seed, [300.0 + seed] * 3, True)
            write_control(tmp_path, task, dataset, seed, [control_scores + seed + 0.5] * 3)
    text, readme, _ = report.report(str(tmp_path), reps=100)
    row = next(line for line in text.splitlines() if line.startswith("| *Ours:*"))
    assert reading in readme.splitlines()[-1]  # the README's results end on what the control says
    if control_scores < 200:  # B3C+CODA clearly above the control, the control not clearly above B3C
        assert "P(B3C+CODA > control) = 1.000 [1.000, 1.000]" in row and "P(control > B3C) = 0.667" in row
        assert row.endswith("| 2 x 3 | open: 2 of 6 cases run; so far supported (a clear gain) |")
    else:  # the control clearly above B3C, B3C+CODA level with it
        assert "P(control > B3C) = 1.000 [1.000, 1.000]" in row
        assert "0 of 6 same-seed, same-rollout pairs, 6 tied" in row
        assert row.endswith("| 2 x 3 | open: 2 of 6 cases run; so far inconclusive (the interval includes 0.5 and "
                            "reaches beyond [0.4, 0.6]) |")
    assert reading in text
    # the per-case table sets the three side by side, and the control runs are not pooled into B3C+CODA's column
    assert f"| hc-k1 e | 101.0 +- 1.0 (3) | {control_scores + 1.5:.1f} +- 1.0 (3) | 301.0 +- 1.0 (3) | 100.0 / " \
           f"{control_scores + 0.5:.1f} / 300.0 |" in text


def test_two_rollouts_with_one_mean_to_a_decimal_are_told_apart_by_their_fingerprints(tmp_path):
    def run(name, mean, fingerprint=None):
        write_run(tmp_path, name, "sw-k0", "e-m2", 0, [300.0] * 3, "coda" in name, dataset_mean=mean)
        record = json.loads((tmp_path / name / "run.json").read_text())
        if fingerprint:
            record["dataset"]["fingerprint"] = fingerprint
        (tmp_path / name / "run.json").write_text(json.dumps(record))
        return runs.read_run(str(tmp_path / name))

    base, coda = run("b3c__sw-k0__e-m2__0", 226.26, "84825b35444b7b61"), run("b3c_coda__sw-k0__e-m2__0", 226.30, "0b42")
    assert not runs.same_rollout(base, coda)  # the means agree to a decimal, the rollouts do not
    assert runs.same_rollout(base, run("b3c_coda_self__sw-k0__e-m2__0", 226.26, "84825b35444b7b61"))
    old = run("b3c__sw-k0__e-m2__1", 226.30)  # an older record, without a fingerprint: the mean decides
    assert runs.same_rollout(old, coda) and not runs.same_rollout(old, run("b3c__sw-k0__e-m2__2", 226.41))


def test_the_controls_block_takes_each_seeds_run_on_the_controls_rollout(tmp_path):
    """Where a committed B3C or B3C+CODA run saw another rollout than the control of its seed, the control's block
    and per-case table take that seed's rerun on the control's rollout; the claims of Table 1 keep the committed one."""
    for seed in (0, 1):
        mean = 1100.0 if seed == 0 else 1000.0  # the committed seed 0 saw another CPU's rollout
        write_run(tmp_path, f"b3c__hc-k1__e__{seed}", "hc-k1", "e", seed, [500.0 - 399 * seed] * 3, False,
                  dataset_mean=mean)
        write_run(tmp_path, f"b3c_coda__hc-k1__e__{seed}", "hc-k1", "e", seed, [300.0 + seed] * 3, True,
                  dataset_mean=mean)
        write_control(tmp_path, "hc-k1", "e", seed, [150.0 + seed] * 3)
    write_run(tmp_path / "reruns", "b3c__hc-k1__e__0__rerun", "hc-k1", "e", 0, [100.0] * 3, False)
    text, _, _ = report.report(str(tmp_path), reps=100)
    control_section = text.split("The control (`--self-only`")[1]
    row = next(line for line in control_section.splitlines() if line.startswith("| hc-k1 e | "))
    assert row.startswith("| hc-k1 e | 100.5 +- 0.7 (2) | 150.5 +- 0.7 (2) | 300.5 +- 0.7 (2) | - |")  # no CODA rerun
    control_row = next(line for line in text.splitlines() if line.startswith("| *Ours:*"))
    assert "P(control > B3C) = 1.000 [1.000, 1.000]" in control_row  # against 500 and 101 it would be 0.5
    assert "1 of 1 same-seed, same-rollout pairs" in control_row  # seed 0's B3C+CODA saw another rollout
