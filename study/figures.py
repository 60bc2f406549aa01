"""The figures of RESULTS.md and the docs pages (PNG files without a date stamp: the same results give the same
bytes)."""

import os

import numpy as np

from runs import COLUMNS, FULLY_OBSERVABLE, LABELS, Run, dataset_mean_of, row_key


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
    """One colour per variant across the 1e6 figure's line styles: without communication blue, with it red, the
    control (self only) green."""
    return "tab:green" if column.endswith("_self") else "tab:red" if column.endswith("_coda") else "tab:blue"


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
    paragraphs = [] if finished else ["No 1e6 run has finished yet (`python study/sweep.py --suite headline-1e6`)."]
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
        *critic_values(long_runs, figures, plt),
        "The CPU each ran on rolled out the dataset it trained on (an Intel Xeon's rollout differs from "
        "an AMD EPYC's, [docs/datasets.md](docs/datasets.md)), so only runs with the same dataset mean "
        "compare as a pair:",
        "| 1e6 run | CPU | dataset mean / max | score (mean of the last three evaluations) |\n"
        "|---|---|---|---|\n" + "\n".join(rows),
    ]
    return "\n\n".join(paragraphs) + "\n"


def critic_values(long_runs: list, figures: str, plt) -> list[str]:
    """The 1e6 B3C runs' critic against what it estimates: Q_tot of the policy's and the data's actions (the
    logged means over each row's batches) and the discounted return-to-go of the evaluation episodes, where the
    run logged it (runs begun before the column have none)."""
    long_runs = [(r, rerun) for r, rerun in long_runs if r.critic]
    if not long_runs:
        return []
    cases = sorted({r.case for r, _ in long_runs})
    fig, axes = plt.subplots(1, len(cases), figsize=(6.5 * len(cases), 4.4), squeeze=False)
    for ax, case in zip(axes.flat, cases):
        for run, rerun in (pair for pair in long_runs if pair[0].case == case):
            iteration, q_data, q_policy, discounted = zip(*run.critic)
            style = {"color": colour(run.column), "alpha": 0.5 if rerun else 1.0}
            name = f"{LABELS[run.column]}{' rerun' if rerun else ''}"
            ax.plot(iteration, q_policy, "-", label=f"{name}: Q of the policy's actions", **style)
            ax.plot(iteration, q_data, "--", label=f"{name}: Q of the data's actions", **style)
            returned = [(x, g) for x, g in zip(iteration, discounted) if g is not None]
            if returned:
                ax.plot(*zip(*returned), "o", markersize=3, label=f"{name}: discounted return", **style)
        ax.set(title=" ".join((LABELS[case[0]], case[1], case[2])), xlabel="iteration", ylabel="Q_tot")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=2)
    fig.tight_layout()
    return [
        "The critic of each 1e6 B3C run: Q_tot of the policy's actions (solid) and of the data's (dashed), the mean "
        "over each logged row's batches, and, where the run logged it, the discounted return-to-go that the policy "
        "earned over its evaluation episodes' steps (dots), which the policy's Q estimates; a Q that climbs far "
        "above it is the critic overestimating.",
        f"![the critic of the 1e6 runs]({save(fig, 'long_runs_critic.png', figures)})",
    ]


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
