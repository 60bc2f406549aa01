"""What the study runs: the suites of training runs (each run a Spec), the paper's Table 1 beside which they are
reported, and the groups of cases the claims are made over. No torch here: listing the suites is instant.

    python study/sweep.py --suite tier1 --dry-run      # the runs of a suite, and which are done
"""

import os
import sys
from dataclasses import dataclass, replace
from itertools import product

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the project's root: the training scripts



# the algorithms a grid can run: the run names' prefix and the script. A copy of an algorithm file is one line
# more, e.g. "my_b3c": "my_b3c.py" (docs/add_your_own.md, Adding an algorithm)
SCRIPTS = {"b3c": "b3c_coda.py", "omiga": "omiga_coda.py"}


PROTOCOL = {"iterations": 100_000, "eval_every": 10_000}  # RESULTS.md's protocol


@dataclass(frozen=True)
class Spec:
    """One training run of the grid."""

    algorithm: str  # b3c or omiga
    comm: bool
    task: str
    dataset: str
    seed: int
    alpha: float | None = None  # None: Table 2 (B3C) or 10 (OMIGA)
    obs_convention: str = "raw"
    iterations: int | None = None  # None: the sweep's --iterations and --eval-every
    eval_every: int | None = None
    rerun: int = 0  # the n-th training again of a committed run's setting and seed, recorded apart (results/reruns/)
    dataset_episodes: int | None = None  # None: the scripts' 1000 episodes per rolled-out dataset
    self_only: bool = False  # the control (--self-only): the CODA actor, each agent attending only to itself

    @property
    def name(self) -> str:
        variant = f"{self.algorithm}{'_coda' if self.comm else ''}{'_self' if self.self_only else ''}"
        name = f"{variant}__{self.task}__{os.path.basename(self.dataset)}__{self.seed}"
        if self.alpha is not None:
            name += f"__alpha{self.alpha}"
        if self.obs_convention != "raw":
            name += f"__obs_{self.obs_convention}"
        if self.iterations is not None:
            name += f"__iterations{self.iterations}"
        if self.dataset_episodes is not None:  # a smaller dataset never passes for the full one
            name += f"__episodes{self.dataset_episodes}"
        return name + {0: "", 1: "__rerun"}.get(self.rerun, f"__rerun{self.rerun}")

    def record(self, results_dir: str) -> str:
        """Where the run's record goes: results/<run>/, or results/reruns/<run>/ for a rerun."""
        return os.path.join(results_dir, "reruns" if self.rerun else "", self.name)

    def schedule(self, iterations: int, eval_every: int) -> tuple[int, int]:
        """The run's iterations and evaluation interval: its own, else the sweep's."""
        return self.iterations or iterations, self.eval_every or eval_every

    def command(self, iterations: int, eval_every: int, eval_episodes: int = 0) -> list[str]:
        iterations, eval_every = self.schedule(iterations, eval_every)
        args = [
            sys.executable,
            os.path.join(ROOT, SCRIPTS[self.algorithm]),
            "--task",
            self.task,
            "--dataset",
            self.dataset,
            "--comm" if self.comm else "--no-comm",
            "--seed",
            str(self.seed),
            "--iterations",
            str(iterations),
            "--eval-every",
            str(eval_every),
            "--threads",
            "1",
            "--run-name",
            self.name,
        ]
        if self.alpha is not None:
            args += ["--alpha", str(self.alpha)]
        if self.obs_convention != "raw":
            args += ["--obs-convention", self.obs_convention]
        if self.dataset_episodes is not None:
            args += ["--dataset-episodes", str(self.dataset_episodes)]
        if self.self_only:
            args += ["--self-only"]
        if self.task.startswith("pp-"):  # the paper's convention on predator-prey (RESULTS.md, Protocol)
            args += ["--time-limits-terminal"]
        return args + (["--eval-episodes", str(eval_episodes)] if eval_episodes else [])


def grid(algorithms, tasks_datasets, seeds, alphas=(None,), variants=(True, False), obs_convention="raw") -> list[Spec]:
    """Seed by seed, and both variants of a case side by side: a sweep cut off early still holds paired runs."""
    return [
        Spec(a, comm, t, d, s, alpha, obs_convention)
        for s, (t, d), alpha, a, comm in product(seeds, tasks_datasets, alphas, algorithms, variants)
    ]


def table_2_alphas(task: str, dataset: str, alphas) -> list:
    """An alpha sweep: Table 2's alpha is the protocol's run (no suffix), the others are named by their value."""
    table_2 = TIER_3_TABLE_2_ALPHA.get((task, dataset))
    if table_2 is None:
        sys.path.insert(0, ROOT)
        import b3c_coda  # imports torch: only an ad-hoc alpha grid needs it

        chosen = b3c_coda.paper_alpha_m(task, dataset)
        table_2 = chosen[0] if chosen else None
    return [None if table_2 is not None and float(a) == float(table_2) else float(a) for a in alphas]


# Table 2's alpha on the two cases of the alpha sweep (b3c_coda.PAPER_ALPHA_M; a test keeps them equal), so that
# listing the suites (the report.s status table) needs no torch
TIER_3_TABLE_2_ALPHA = {("hc-k1", "m2"): 4, ("hc-k0", "m1-m2"): 1}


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


# partially observable MuJoCo cases run by tier1 and tier2 (and hc-k1 m2 at Table 2's alpha by tier3)
PARTIAL_CASES_RUN = {
    ("hc-k1", "e-m1"),
    ("hc-k1", "e-m2"),
    ("sw-k0", "e-m2"),
    ("hc-k0", "m1-m2"),
    ("hc-k1", "e"),
    ("hc-k1", "m2"),
}


# the cases of Table 1 in the paper's row order: fully observable MuJoCo, partially observable MuJoCo, predator-prey
FULL_CASES = [case for case in PAPER_TABLE_1 if case[0] in FULLY_OBSERVABLE]


PREDATOR_PREY_CASES = [case for case in PAPER_TABLE_1 if case[0].startswith("pp-")]


PARTIAL_CASES = [case for case in PAPER_TABLE_1 if case not in FULL_CASES + PREDATOR_PREY_CASES]


# the partially observable MuJoCo cases that tiers 1-3 do not run, where B3C has seed 0 only (b3c-partial)
B3C_PARTIAL_CASES = [case for case in PARTIAL_CASES if case not in PARTIAL_CASES_RUN]


# the block of cases with three seeds of both variants behind the partial-observability claim of B3C (RESULTS.md)
CONTROL_CASES = [("hc-k1", "e"), ("hc-k1", "e-m1"), ("hc-k1", "e-m2"), ("hc-k0", "m1-m2"), ("sw-k0", "e-m2"),
                 ("pp-0.5", "e-m")]


# the fully observable cases but tier 2's hop mr, which has its three seeds
OMIGA_FULL_CASES = [case for case in FULL_CASES if case != ("hop", "mr")]


SUITES = (
    "tier1",
    "tier2",
    "tier3",
    "obs",
    "headline-1e6",
    "full-1e6",
    "omiga-full",
    "b3c-partial",
    "reruns",
    "omiga-full-seeds",
    "b3c-partial-seeds",
    "omiga-partial",
    "b3c-full",
    "predator-prey",
    "b3c-control",
    "control-1e6",
    "b3c-full-control",
    "b3c-own-alpha",
    "full-1e6-seed1",
)


def suite(name: str) -> list[Spec]:
    seeds = (0, 1, 2)
    if name == "tier1":  # the headline claims, where the paper finds the largest communication gains
        return grid(["b3c"], [("hc-k1", "e-m1"), ("hc-k1", "e-m2"), ("sw-k0", "e-m2"), ("hc-k0", "m1-m2")], seeds)
    if name == "tier2":  # controls, and OMIGA's claim
        return grid(["b3c"], [("hc-k1", "e"), ("hc", "e"), ("pp-0.5", "e-m")], seeds) + grid(
            ["omiga"], [("hop", "mr")], seeds
        )
    if name == "tier3":  # the alpha sweep of Fig. 3
        return [
            spec
            for case in (("hc-k1", "m2"), ("hc-k0", "m1-m2"))
            for spec in grid(["b3c"], [case], (0,), table_2_alphas(*case, (1, 2, 4, 8)))
        ]
    if name == "obs":  # the observation convention on fully observable data, where OMIGA's claim lives
        return grid(["omiga"], [("hop", "mr")], (0,), obs_convention="omiga")
    if name == "headline-1e6":  # the paper's protocol on the headline case: 1e6 iterations, evaluated every 5e4
        pair = [
            Spec("b3c", comm, "hc-k1", "e-m2", 0, iterations=1_000_000, eval_every=50_000) for comm in (True, False)
        ]
        # B3C+CODA again, on the rollout B3C trained on where another CPU rolled out the first B3C+CODA's dataset
        return pair + [replace(pair[0], rerun=1)]
    if name == "full-1e6":  # the paper's protocol on fully observable hc e, where B3C+CODA should add little
        return [Spec("b3c", comm, "hc", "e", 0, iterations=1_000_000, eval_every=50_000) for comm in (True, False)]
    if name == "omiga-full":  # OMIGA on the fully observable cases, where the paper's OMIGA claims live
        return grid(["omiga"], OMIGA_FULL_CASES, (0,))
    if name == "omiga-full-seeds":  # seeds 1 and 2 of omiga-full, so that the OMIGA claims rest on three seeds
        return grid(["omiga"], OMIGA_FULL_CASES, (1, 2))
    if name == "b3c-partial":  # B3C on the partially observable MuJoCo cases that tier 1 and 2 do not hold
        return grid(["b3c"], B3C_PARTIAL_CASES, (0,))
    if name == "b3c-partial-seeds":  # seeds 1 and 2 where B3C has seed 0 only, so that Fig. 5 has three a point
        return grid(["b3c"], B3C_PARTIAL_CASES + [("hc-k1", "m2")], (1, 2))
    if name == "omiga-partial":  # OMIGA under partial observability, where the paper finds it gains little
        return grid(["omiga"], PARTIAL_CASES, seeds)
    if name == "b3c-full":  # B3C under full observability, where the paper finds communication adds little
        return grid(["b3c"], FULL_CASES, seeds)
    if name == "predator-prey":  # both algorithms on every predator-prey dataset of Table 1
        return grid(["b3c", "omiga"], PREDATOR_PREY_CASES, seeds)
    if name == "reruns":  # seed 0 again of the +CODA cases committed before runs kept their final actor
        committed = suite("tier1") + suite("tier2") + suite("tier3") + grid(["omiga"], [("hc-k1", "e")], (0,))
        return list(
            dict.fromkeys(
                replace(spec, rerun=1) for spec in committed if spec.comm and spec.seed == 0 and spec.alpha is None
            )
        )
    if name == "b3c-control":  # the control of the partial-observability claim: CODA's actor attending only to itself
        control = [Spec("b3c", True, t, d, s, self_only=True) for s in seeds for t, d in CONTROL_CASES]
        # the committed seed-0 pairs saw rollouts of another CPU: both variants again, on the control's rollout. sw-k0's
        # first B3C+CODA rerun trained on the swimmer's former axes, before envs.py took MaMuJoCo's: a second one
        partners = [replace(spec, rerun=2 if spec.comm and spec.task == "sw-k0" else 1)
                    for spec in grid(["b3c"], CONTROL_CASES, (0,))]
        # sw-k0's committed seeds 1 and 2 of both variants also trained in the former axes: again, in MaMuJoCo's
        swimmer = [replace(spec, rerun=1) for spec in grid(["b3c"], [("sw-k0", "e-m2")], (1, 2))]
        return control[: len(CONTROL_CASES)] + partners + control[len(CONTROL_CASES) :] + swimmer
    if name == "control-1e6":  # the control at the paper's protocol on the headline case, beside headline-1e6
        return [Spec("b3c", True, "hc-k1", "e-m2", 0, iterations=1_000_000, eval_every=50_000, self_only=True)]
    if name == "b3c-full-control":  # the control on fully observable hc mr, where B3C falls and B3C+CODA does not
        return [Spec("b3c", True, "hc", "mr", s, self_only=True) for s in (0, 1)]
    if name == "b3c-own-alpha":  # B3C on hc mr at alpha 1, the official B3C code's value (Table 2's is 16)
        return [Spec("b3c", False, "hc", "mr", s, alpha=1.0) for s in (0, 1)]
    if name == "full-1e6-seed1":  # B3C+CODA's seed 1 on hc e at 1e6: is seed 0's fall, beside B3C, one seed's?
        return [Spec("b3c", True, "hc", "e", 1, iterations=1_000_000, eval_every=50_000)]
    raise ValueError(f"unknown suite {name!r}: {', '.join(SUITES)}")
