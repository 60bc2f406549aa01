"""Behaviour of results.py: run scores, the Table 1 layout, rliable aggregates, and byte-identical reports, on
results the test writes."""

import csv
import json
import os

import pytest

import results


def write_run(root, name, task, dataset, seed, returns, comm, iterations=120_000, dataset_mean=1000.0, messages=None,
              eval_every=None):
    """A run record as the training scripts write it: a row between evaluations, then the evaluation row; by
    default the returns are the run's evaluations from the first to the last."""
    folder = root / name
    folder.mkdir(parents=True)
    eval_every = eval_every or iterations // len(returns)
    args = {"task": task, "dataset": dataset, "comm": comm, "seed": seed, "iterations": iterations, "alpha": None,
            "eval_every": eval_every}
    (folder / "args.md").write_text("| argument | value |\n|---|---|\n" + "".join(f"| {k} | {v} |\n" for k, v in args.items()))
    with open(folder / "metrics.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["iteration", "seconds", "critic_loss", "eval_return_mean", "eval_return_std", "normalized_score",
                         "iterations_per_second"])
        for i, value in enumerate(returns, 1):
            writer.writerow([i * eval_every - eval_every // 2, 1.0, 0.5, "", "", "", 50.0])  # a row without an evaluation
            writer.writerow([i * eval_every, 2.0, 0.4, value, 10.0, value / dataset_mean, 50.0])
    (folder / "dataset.json").write_text(json.dumps({"episodes": 10, "transitions": 100, "return_mean": dataset_mean,
                                                     "return_std": 300.0, "return_min": 0.0, "return_max": 2000.0,
                                                     "cv": 0.3, "task": task, "dataset": dataset}))
    if messages:
        (folder / "messages.json").write_text(json.dumps(messages))


@pytest.fixture
def study(tmp_path):
    root = tmp_path / "results"
    for seed in range(3):
        write_run(root, f"b3c__hc-k1__e-m2__{seed}", "hc-k1", "e-m2", seed, [500, 900, 1000 + seed, 1100, 1200], False)
        write_run(root, f"b3c_coda__hc-k1__e-m2__{seed}", "hc-k1", "e-m2", seed, [500, 2000, 3000, 3000, 3000 + 30 * seed],
                  True, messages={"own": [3000.0, 5.0], "shuffled": [1500.0, 9.0], "mean": [2500.0, 7.0]})
        write_run(root, f"b3c__hc-k1__e__{seed}", "hc-k1", "e", seed, [100, 200, 300], False)
        write_run(root, f"b3c_coda__hc-k1__e__{seed}", "hc-k1", "e", seed, [100, 200, 400], True)
    write_run(root, "b3c__hc-k1__m2__0__alpha8.0", "hc-k1", "m2", 0, [1, 2, 3], False)
    write_run(root, "b3c_coda__hc-k1__e-m1__0", "hc-k1", "e-m1", 0, [1, 2], True, eval_every=10_000)  # cut off
    return root


def test_score_is_the_mean_of_the_last_three_evaluations(study):
    run = results.read_run(str(study / "b3c__hc-k1__e-m2__2"))
    assert run.complete and run.score == pytest.approx((1002 + 1100 + 1200) / 3)
    assert run.normalised == pytest.approx(run.score / 1000.0)
    assert run.case == ("b3c", "hc-k1", "e-m2", "") and run.seed == 2
    assert results.read_run(str(study / "b3c__hc-k1__m2__0__alpha8.0")).setting == "alpha8.0"
    assert not results.read_run(str(study / "b3c_coda__hc-k1__e-m1__0")).complete


def test_report_tables_and_aggregates(study):
    text = results.report(str(study), reps=400)
    coda = [(3000 + 3000 + 3000 + 30 * s) / 3 for s in range(3)]
    mean, std = sum(coda) / 3, (sum((c - sum(coda) / 3) ** 2 for c in coda) / 3) ** 0.5
    row = next(line for line in text.splitlines() if line.startswith("| hc-k1 e-m2 | 1000.0 / 2000.0 |"))
    assert f"{mean:.1f} +- {std:.1f} (3)" in row and "3320.6 +- 319.2" in row  # ours beside the paper's
    assert "| partial, X = B3C | 1.000 [1.000, 1.000] | 2 x 3 |" in text  # B3C+CODA beats B3C in every pair
    assert "| b3c_coda__hc-k1__e-m2__0 | 3000.0 +- 5.0 | 1500.0 +- 9.0 | 2500.0 +- 7.0 |" in text
    assert "Unfinished: b3c_coda__hc-k1__e-m1__0 (20,000 iterations)" in text
    assert not any(line.startswith("| hc-k1 e-m1 |") for line in text.splitlines())  # no row for a cut-off run
    assert "| tier1 | 6/24 | B3C hc-k1 e-m2 | B3C hc-k1 e-m1 (0/6), " in text  # per-suite progress
    assert "| tier2 | 6/24 | B3C hc-k1 e | B3C hc e (0/6), " in text
    assert "| B3C | hc-k1 m2 | alpha8.0 |" in text
    for figure in ("learning_curves.png", "figure4_normalised_scores.png", "figure5_gain_against_cv.png",
                   "figure3_alpha.png"):
        assert f"(results/figures/{figure})" in text and (study / "figures" / figure).exists()


def test_aggregates_take_the_largest_block_of_cases_by_seeds(study):
    """A case with one seed of each variant must not cut the other cases down to one seed each."""
    write_run(study, "b3c__sw-k0__e-m2__0", "sw-k0", "e-m2", 0, [100, 200, 300], False)
    write_run(study, "b3c_coda__sw-k0__e-m2__0", "sw-k0", "e-m2", 0, [100, 200, 50], True)
    text = results.report(str(study), reps=400)
    assert "| partial | B3C+CODA | 2 x 3 |" in text  # 2 cases x 3 seeds hold more scores than 3 x 1
    assert "| partial, X = B3C | 1.000 [1.000, 1.000] | 2 x 3 |" in text  # sw-k0, where CODA loses, left out
    assert "CVs or gains are all equal, so a rank correlation is undefined" in text  # every CV here is 0.3


def test_a_row_whose_runs_saw_different_rollouts_lists_each_dataset(study):
    """Seed 3 trained on a rebuild of the dataset (another CPU): the row names both datasets, and the run is
    normalised by its own dataset's mean."""
    write_run(study, "b3c__hc-k1__e__3", "hc-k1", "e", 3, [100, 200, 300], False, dataset_mean=800.0)
    text = results.report(str(study), reps=400)
    assert any(line.startswith("| hc-k1 e | 800.0 / 2000.0 or 1000.0 / 2000.0 |") for line in text.splitlines())
    assert any(line.startswith("| hc-k1 e-m2 | 1000.0 / 2000.0 |") for line in text.splitlines())
    assert results.read_run(str(study / "b3c__hc-k1__e__3")).normalised == pytest.approx(200 / 800)


def test_the_same_results_give_the_same_bytes(study):
    first = results.report(str(study), reps=400)
    figures = {name: (study / "figures" / name).read_bytes() for name in os.listdir(study / "figures")}
    assert results.report(str(study), reps=400) == first
    assert figures == {name: (study / "figures" / name).read_bytes() for name in os.listdir(study / "figures")}


def test_a_folder_of_another_script_is_refused(tmp_path):
    write_run(tmp_path, "sac__hc__e__0", "hc", "e", 0, [1, 2, 3], False)
    with pytest.raises(ValueError, match="starts with one of"):
        results.read_runs(str(tmp_path))


def test_the_readme_results_table_is_what_results_holds():
    """Every row of the README's Results table restates results/: scores, message evaluations and the paper."""
    table = results.by_case(results.read_runs())
    with open(os.path.join(os.path.dirname(results.RESULTS), "README.md")) as f:
        rows = [line.strip().strip("|").split("|") for line in f if line.startswith(("| B3C |", "| OMIGA |"))]
    assert rows, "the README has no Results rows"
    for algorithm, case, without, with_comm, messages, paper in [[cell.strip() for cell in row] for row in rows]:
        family, (task, dataset) = algorithm.lower(), case.split(" ")
        columns, paper_values = table[(family, task, dataset, "")], results.PAPER_TABLE_1[(task, dataset)]
        coda = columns[f"{family}_coda"]
        own, shuffled = (sum(r.messages[kind][0] for r in coda) / len(coda) for kind in ("own", "shuffled"))
        base_paper, coda_paper = (paper_values[results.COLUMNS.index(c)][0] for c in (family, f"{family}_coda"))
        assert [without, with_comm, messages, paper] == [
            results.fmt([r.score for r in columns[family]]), results.fmt([r.score for r in coda]),
            f"{own:.1f} / {shuffled:.1f}", f"{base_paper:.1f} / {coda_paper:.1f}"], f"README row {algorithm} {case}"


def test_the_alpha_sweep_compares_every_alpha_on_the_seeds_it_ran(study):
    """Seeds 0 and 1 ran at Table 2's alpha (4 on hc-k1 m2), only seed 0 at alpha 8: the Table 2 cell is seed 0's."""
    write_run(study, "b3c__hc-k1__m2__0", "hc-k1", "m2", 0, [10, 20, 30], False)
    write_run(study, "b3c__hc-k1__m2__1", "hc-k1", "m2", 1, [100, 200, 300], False)
    text = results.report(str(study), reps=400)
    assert "| hc-k1 m2 | 4 (Table 2) | 20.0 (1) |  |" in text
    assert "| hc-k1 m2 | 8 | 2.0 (1) |  |" in text
