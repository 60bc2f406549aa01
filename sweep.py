"""Run a grid of training runs, locally in parallel or on Slurm, and keep each finished run's record in results/.

    python sweep.py --suite tier1 --workers 2          # the paper's headline cases, 3 seeds
    python sweep.py --suite tier1 --dry-run            # the runs, and which are done
    python sweep.py --algorithms b3c --tasks hc-k1 --datasets m2 --alphas 1 8 --seeds 0   # an ad-hoc grid
    python sweep.py --suite tier2 --launcher slurm --slurm-partition cpu --slurm-time 600

Each run is a subprocess of b3c_coda.py or omiga_coda.py with one torch thread, under the run name the script
would choose (plus `__alpha<value>` off Table 2's alpha, `__obs_<convention>` off the raw observations). A
finished run is skipped, an unfinished one resumes from its checkpoint, and a failed one is reported with the
tail of its log while the rest go on. When a run finishes, its run.json, metrics.csv, args.md and dataset.json are
copied to results/<run>/ with its final actor (actor.pt, float32); a +CODA run also commits its returns under
the message ablations (messages.json) and its noise floor (noise_floor.json). A rerun (`--suite reruns`: a committed run's setting and seed again, under the
name plus `__rerun`) is recorded in results/reruns/<run>/ instead. `python results.py` then writes RESULTS.md
from results/.
"""

import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from itertools import product
from typing import Literal

ROOT = os.path.dirname(os.path.abspath(__file__))
STOPPED = 75  # record.STOPPED, the exit status of a run that SIGUSR2 stopped at a checkpoint (copied: no torch here)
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
    rerun: bool = False  # the same setting and seed as a committed run, recorded apart (results/reruns/)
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
        return name + ("__rerun" if self.rerun else "")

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
# listing the suites (results.py's status) needs no torch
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
        return pair + [replace(pair[0], rerun=True)]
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
                replace(spec, rerun=True) for spec in committed if spec.comm and spec.seed == 0 and spec.alpha is None
            )
        )
    if name == "b3c-control":  # the control of the partial-observability claim: CODA's actor attending only to itself
        control = [Spec("b3c", True, t, d, s, self_only=True) for s in seeds for t, d in CONTROL_CASES]
        # the committed seed-0 pairs saw rollouts of another CPU: both variants again, on the control's rollout
        partners = [replace(spec, rerun=True) for spec in grid(["b3c"], CONTROL_CASES, (0,))]
        return control[: len(CONTROL_CASES)] + partners + control[len(CONTROL_CASES) :]
    if name == "control-1e6":  # the control at the paper's protocol on the headline case, beside headline-1e6
        return [Spec("b3c", True, "hc-k1", "e-m2", 0, iterations=1_000_000, eval_every=50_000, self_only=True)]
    if name == "b3c-full-control":  # the control on fully observable hc mr, where B3C falls and B3C+CODA does not
        return [Spec("b3c", True, "hc", "mr", s, self_only=True) for s in (0, 1)]
    if name == "b3c-own-alpha":  # B3C on hc mr at alpha 1, the official B3C code's value (Table 2's is 16)
        return [Spec("b3c", False, "hc", "mr", s, alpha=1.0) for s in (0, 1)]
    raise ValueError(f"unknown suite {name!r}: {', '.join(SUITES)}")


# ---------------------------------------------------------------------------------------------------
# one run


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
            raise ValueError(
                f"{path}: row {number} is at iteration {iteration}, not after the previous row's {previous}"
            )
        previous = iteration
        not_finite = [name for name, field in zip(header, row) if field and not math.isfinite(float(field))]
        if not_finite:  # a NaN evaluation or loss
            raise ValueError(f"{path}: row {number} (iteration {iteration}) holds {', '.join(not_finite)} "
                             f"that is not finite")
        if all(v is None for v in values):
            continue
        if any(v is None for v in values):
            raise ValueError(f"{path}: row {number} (iteration {iteration}) has only some of the evaluation columns")
        if len(evaluations) >= len(expected) or iteration != expected[len(evaluations)]:
            where = f"{expected[len(evaluations)]}" if len(evaluations) < len(expected) else "no further iteration"
            raise ValueError(
                f"{path}: row {number} evaluates at iteration {iteration}, where the protocol "
                f"(--iterations {iterations}, --eval-every {eval_every}) evaluates at {where}"
            )
        evaluations.append((iteration, *values))
    return evaluations


def evaluations(folder: str) -> list[tuple[int, float, float, float]]:
    """The evaluations of a run's record (read_metrics checks every row); [] before the first."""
    if not os.path.exists(os.path.join(folder, "metrics.csv")) or not os.path.exists(os.path.join(folder, "run.json")):
        return []
    with open(os.path.join(folder, "run.json")) as f:
        args = json.load(f)["args"]
    return read_metrics(os.path.join(folder, "metrics.csv"), int(args["iterations"]), int(args["eval_every"]))


def finished(folder: str, iterations: int) -> bool:
    done = evaluations(folder)
    return bool(done) and done[-1][0] >= iterations


# The training process gets SIGKILL when the sweep ends, however it ends (Linux's PR_SET_PDEATHSIG, which exec
# keeps); it exits at once if the sweep was already gone before that was set.
LAUNCHER = (
    "import ctypes, os, signal, sys; ctypes.CDLL(None).prctl(1, signal.SIGKILL); "  # 1: PR_SET_PDEATHSIG
    "os.getppid() == int(sys.argv[1]) or sys.exit('the sweep ended before this run started'); "
    "os.execv(sys.executable, [sys.executable, *sys.argv[2:]])"
)


def child(command: list[str]) -> list[str]:
    """A command of this Python that ends with the sweep (on Linux; elsewhere as given)."""
    return [sys.executable, "-c", LAUNCHER, str(os.getpid()), *command[1:]] if sys.platform == "linux" else command


# the message ablations of every +CODA run's final actor (messages.py)
ABLATIONS = ("own", "others-shuffled", "others-mean", "self-only", "output-shuffled")


def commit_actor(run_dir: str, target: str) -> str:
    """results/<run>/actor.pt: the final model.pt as it was evaluated (float32), so that any evaluation, ablation
    or picture can be redone without training again, and the ablation's "own" is the run's final evaluation."""
    tmp, path = os.path.join(target, f"actor.pt.tmp.{os.getpid()}"), os.path.join(target, "actor.pt")
    shutil.copyfile(os.path.join(run_dir, "model.pt"), tmp)
    os.replace(tmp, path)
    return path


# the evaluation seeds of an actor's noise floor: its own return on episodes other than its training seed's
NOISE_FLOOR_SEEDS = (1, 2, 3)


def message_scores(spec: Spec, actor: str, workdir: str, eval_episodes: int, job=None) -> tuple[dict, dict]:
    """The committed actor's return under each message ablation on the evaluation episodes of spec's seed
    (messages.json), and its own return on those of NOISE_FLOOR_SEEDS (noise_floor.json): one messages.py run
    (`job` as for run_one)."""
    output = os.path.join(workdir, "logs", f"{spec.name}.messages.json")
    command = [sys.executable, os.path.join(ROOT, "messages.py"), actor, "--messages", *ABLATIONS, "--seed",
               str(spec.seed), "--noise-floor", *map(str, NOISE_FLOOR_SEEDS), "--threads", "1", "--eval-episodes",
               str(eval_episodes), "--output", output]
    process = subprocess.Popen(child(command), cwd=workdir, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               text=True)
    if job is not None:
        job.process = process
    _, stderr = process.communicate()
    if process.returncode != 0:
        raise RuntimeError(f"messages.py {actor} --messages {' '.join(ABLATIONS)} failed "
                           f"({ended(process.returncode)}): {stderr.strip()[-500:]}")
    with open(output) as f:
        evaluation = json.load(f)
    messages = {"actor": os.path.basename(actor), "episodes": evaluation["episodes"],
                **{name: [scores["return_mean"], scores["return_std"]]
                   for name, scores in evaluation["evaluations"].items()}}
    return messages, {"actor": os.path.basename(actor), **evaluation["noise_floor"]}


def copy_atomic(source: str, target: str):
    tmp = f"{target}.tmp.{os.getpid()}"
    shutil.copyfile(source, tmp)
    os.replace(tmp, target)


def collect(spec: Spec, workdir: str, results_dir: str, eval_episodes: int = 0, job=None):
    """Copy a finished run's record to results/<run>/: run.json, args.md, dataset.json and metrics.csv, its final
    actor (actor.pt), and for a +CODA run its message ablations (messages.json) and noise floor."""
    run_dir, target = os.path.join(workdir, "runs", spec.name), spec.record(results_dir)
    os.makedirs(target, exist_ok=True)
    for name in ("run.json", "args.md", "dataset.json", "metrics.csv"):  # metrics.csv last: it marks the record
        copy_atomic(os.path.join(run_dir, name), os.path.join(target, name))
    actor = os.path.join(target, "actor.pt")
    if not os.path.exists(actor) or (spec.comm and not os.path.exists(os.path.join(target, "messages.json"))):
        commit_actor(run_dir, target)  # a run without communication's too: the control of the probe
    written = [os.path.join(target, name) for name in ("messages.json", "noise_floor.json")]
    if spec.comm and not all(os.path.exists(path) for path in written):
        for path, scores in zip(written, message_scores(spec, actor, workdir, eval_episodes, job)):
            if not os.path.exists(path):
                write_json_atomic(path, scores)


# what park() copies, the checkpoint first: metrics.csv, written before every checkpoint, then holds every row up to
# the copied checkpoint (resume drops the later ones)
PARKED = ("checkpoint.pt", "metrics.csv", "run.json", "args.md", "dataset.json", "model.pt")


def copy_present(source: str, target: str):
    """Copy the files of PARKED that source holds to target, in PARKED's order."""
    os.makedirs(target, exist_ok=True)
    for name in PARKED:
        if os.path.exists(os.path.join(source, name)):
            copy_atomic(os.path.join(source, name), os.path.join(target, name))


def park(spec: Spec, workdir: str, results_dir: str) -> bool:
    """Copy an unfinished run's checkpoint and record to results/<run>/in_progress/, so that a sweep on another
    machine, or after runs/ is gone, resumes it instead of starting again. False if it has no checkpoint."""
    run_dir, parked = os.path.join(workdir, "runs", spec.name), os.path.join(spec.record(results_dir), "in_progress")
    if not os.path.exists(os.path.join(run_dir, "checkpoint.pt")):
        return False
    copy_present(run_dir, parked)
    return True


def unpark(spec: Spec, workdir: str, results_dir: str):
    """A parked run whose runs/ folder holds no checkpoint goes back there, to be resumed."""
    run_dir, parked = os.path.join(workdir, "runs", spec.name), os.path.join(spec.record(results_dir), "in_progress")
    parked_checkpoint, run_checkpoint = os.path.join(parked, "checkpoint.pt"), os.path.join(run_dir, "checkpoint.pt")
    if os.path.exists(parked_checkpoint) and not os.path.exists(run_checkpoint):
        copy_present(parked, run_dir)


def status(spec: Spec, workdir: str, results_dir: str, iterations: int) -> str:
    iterations = spec.iterations or iterations
    if finished(spec.record(results_dir), iterations) and (
        not spec.comm or os.path.exists(os.path.join(spec.record(results_dir), "messages.json"))
    ):
        return "done"
    done = evaluations(os.path.join(workdir, "runs", spec.name))
    if done and done[-1][0] >= iterations:
        return "trained"
    if done:
        return f"partial ({done[-1][0]:,})"
    parked_dir = os.path.join(spec.record(results_dir), "in_progress")
    parked = evaluations(parked_dir)
    if not parked:
        return "todo"
    with open(os.path.join(parked_dir, "run.json")) as f:  # it resumes only where the same dataset rolls out
        cpu = json.load(f)["starts"][-1]["cpu"]
    return f"parked ({parked[-1][0]:,} on {cpu})"


def ended(returncode: int) -> str:
    """How a process ended, in words: its exit status, or the signal that killed it."""
    if returncode == -signal.SIGTERM:
        return "killed by SIGTERM (what scancel, a preemption or a node's shutdown sends)"
    if returncode < 0:
        return f"killed by {signal.Signals(-returncode).name}"
    if returncode == STOPPED:
        return f"stopped at a checkpoint by SIGUSR2 (exit status {STOPPED})"
    return f"exit status {returncode}"


def run_one(spec: Spec, workdir: str, results_dir: str, iterations: int, eval_every: int, eval_episodes: int,
            job=None) -> dict:
    """Train (or resume) one run under workdir/runs/, then collect it. Never raises: a failure comes back with
    how its process ended and its log's tail. The training script decides whether the run is finished (its final
    checkpoint is written). `job`: the SlurmJob running this, told each process it starts."""
    sys.path.insert(0, ROOT)  # a Slurm job starts in the submission folder: the project's modules from its root
    run_dir = os.path.join(workdir, "runs", spec.name)
    log_path = os.path.join(workdir, "logs", f"{spec.name}.log")
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    start, iterations = time.time(), spec.iterations or iterations
    try:
        unpark(spec, workdir, results_dir)
        command = spec.command(iterations, eval_every, eval_episodes)
        if os.path.exists(os.path.join(run_dir, "checkpoint.pt")):
            command.append("--resume")
        with open(log_path, "a") as log:
            process = subprocess.Popen(child(command), cwd=workdir, stdout=log, stderr=subprocess.STDOUT)
            if job is not None:
                job.process = process
            returncode = process.wait()
        if returncode != 0:
            with open(log_path) as log:
                tail = "".join(log.readlines()[-15:])
            return {"name": spec.name, "ok": False, "seconds": time.time() - start,
                    "tail": f"training process {ended(returncode)}\n{tail}"}
        if not finished(run_dir, iterations):
            raise ValueError(f"{run_dir}/metrics.csv does not reach iteration {iterations:,}")
        collect(spec, workdir, results_dir, eval_episodes, job)
        shutil.rmtree(os.path.join(spec.record(results_dir), "in_progress"), ignore_errors=True)
        done = evaluations(spec.record(results_dir))
        with open(os.path.join(spec.record(results_dir), "run.json")) as f:
            trained = json.load(f)["seconds"]  # over all its starts: a resumed or requeued run counts them all
    except Exception as error:  # a failed collection or a refused record is reported like a failed run
        return {
            "name": spec.name,
            "ok": False,
            "seconds": time.time() - start,
            "tail": f"{type(error).__name__}: {error}",
        }
    return {
        "name": spec.name,
        "ok": True,
        "seconds": trained,
        "score": sum(e[1] for e in done[-3:]) / len(done[-3:]),
    }


def exited(pid: int, seconds: float) -> bool:
    """Whether process pid (a child) ends within seconds. It is left unreaped (WNOWAIT), for the Popen.wait that
    a signal handler interrupted."""
    deadline = time.time() + seconds
    while time.time() < deadline:
        try:
            if os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None:
                return True
        except ChildProcessError:  # reaped already
            return True
        time.sleep(0.2)
    return False


class SlurmJob:
    """run_one as a submitit job that survives time limits and preemption. Slurm sends SIGUSR2
    --slurm-signal-delay seconds ahead of the time limit (or at a preemption); submitit then calls checkpoint(),
    which lets the training process write its next checkpoint and end (record.STOPPED), and requeues the job,
    which resumes the run from that checkpoint (at most --slurm-requeues time-outs; preemptions do not count)."""

    def __init__(self, signal_delay: int):
        self.signal_delay, self.process = signal_delay, None

    def __call__(self, *args):
        return run_one(*args, job=self)

    def checkpoint(self, *args):
        import submitit

        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGUSR2)  # Slurm may have sent it too: the run stops once either way
            if not exited(self.process.pid, self.signal_delay - 10):
                self.process.kill()  # its previous checkpoint stands
        return submitit.helpers.DelayedSubmission(SlurmJob(self.signal_delay), *args)


# ---------------------------------------------------------------------------------------------------


@dataclass
class Args:
    suite: str | None = None
    """a named grid (tier1, tier2, tier3, obs, headline-1e6, full-1e6, omiga-full, b3c-partial, reruns,
    omiga-full-seeds, b3c-partial-seeds, omiga-partial, b3c-full, predator-prey; RESULTS.md); or give the grid with
    the options below"""
    algorithms: tuple[Literal["b3c", "omiga"], ...] = ("b3c",)
    """algorithms of an ad-hoc grid"""
    tasks: tuple[str, ...] = ()
    """tasks of an ad-hoc grid (every task with every dataset)"""
    datasets: tuple[str, ...] = ()
    """datasets of an ad-hoc grid"""
    variants: tuple[Literal["comm", "no-comm"], ...] = ("comm", "no-comm")
    """with communication (+CODA), without, or both"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """seeds of an ad-hoc grid"""
    only: tuple[str, ...] = ()
    """run names: of the suite or grid, only these (as --dry-run lists them), in this order"""
    alphas: tuple[float, ...] = ()
    """RL coefficients of an ad-hoc grid (default: Table 2's); Table 2's own value keeps the plain run name"""
    obs_convention: Literal["raw", "omiga"] = "raw"
    """observation convention of an ad-hoc grid on fully observable tasks"""
    iterations: int = PROTOCOL["iterations"]
    """training iterations per run"""
    eval_every: int = PROTOCOL["eval_every"]
    """iterations between evaluations"""
    eval_episodes: int = 0
    """evaluation episodes (0: the scripts' default, 32 for MaMuJoCo and 100 for predator-prey)"""
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)
    """runs at once on this machine (one torch thread each)"""
    dry_run: bool = False
    """list the runs and their state, run nothing"""
    park: bool = False
    """copy every unfinished run's checkpoint and record to results/<run>/in_progress/ and run nothing; commit
    them, and a sweep elsewhere resumes those runs from there (a run longer than one machine's lease)"""
    results_dir: str = os.path.join(ROOT, "results")
    """where finished runs' records go"""
    workdir: str = ROOT
    """where runs/ (checkpoints, models) and logs/ live"""
    launcher: Literal["local", "slurm", "submitit-local", "submitit-debug"] = "local"
    """local: subprocesses here; slurm: a submitit job array; submitit-local/-debug: submitit's executors here"""
    slurm_partition: str = ""
    """Slurm partition"""
    slurm_time: int = 240
    """Slurm time limit of a job, minutes (a run that needs longer is requeued, and resumes)"""
    slurm_cpus: int = 1
    """CPUs per run on Slurm"""
    slurm_gpus: int = 0
    """GPUs per run on Slurm"""
    slurm_mem: int = 0
    """memory per job in MB (--mem; each training process holds about 600 MB); 0: the partition's default"""
    slurm_parallelism: int = 32
    """most runs of the job array at once"""
    slurm_signal_delay: int = 120
    """seconds before the time limit that Slurm warns a job (SIGUSR2): its run stops at its next checkpoint, and
    the job is requeued to resume from there"""
    slurm_requeues: int = 10
    """time limits a run may reach and be requeued before it is reported failed (preemptions do not count)"""
    slurm_poll: int = 10
    """seconds between two looks at the jobs' states (squeue)"""
    slurm_grace: int = 30
    """seconds an ended job's result file may take to appear on a shared file system before the job is reported
    lost"""
    dataset_episodes: int = 0
    """episodes of every rolled-out dataset (0: the scripts' 1000); the run names then end in __episodes<n>"""


def specs_of(args: Args) -> list[Spec]:
    if args.suite:
        specs = suite(args.suite)
    elif not args.tasks or not args.datasets:
        raise SystemExit("give --suite, or an ad-hoc grid with --tasks and --datasets (see --help)")
    else:
        specs = []
        for task, dataset in product(args.tasks, args.datasets):
            alphas = table_2_alphas(task, dataset, args.alphas) if args.alphas else [None]
            specs += grid(
                args.algorithms,
                [(task, dataset)],
                args.seeds,
                alphas,
                [v == "comm" for v in args.variants],
                args.obs_convention,
            )
    if args.dataset_episodes:
        specs = [replace(spec, dataset_episodes=args.dataset_episodes) for spec in specs]
    if not args.only:
        return specs
    by_name = {spec.name: spec for spec in specs}
    unknown = [name for name in args.only if name not in by_name]
    if unknown:
        raise SystemExit(f"--only: {', '.join(unknown)} not in this grid; its runs: {', '.join(by_name)}")
    return [by_name[name] for name in args.only]


def report(result: dict, done: int, total: int, seconds: list[float], workers: int, start: float):
    if result["ok"]:
        line = f"{result['name']}: score {result['score']:.1f} ({result['seconds'] / 60:.0f} min)"
    else:
        line = f"{result['name']}: FAILED after {result['seconds'] / 60:.0f} min; log tail:\n{result['tail']}"
    left = (total - done) * (sum(seconds) / len(seconds)) / workers if seconds else 0
    print(f"[{done}/{total}, {(time.time() - start) / 60:.0f} min, about {left / 60:.0f} min left] {line}", flush=True)


def main(args: Args) -> int:
    if args.launcher == "slurm" and args.slurm_signal_delay < 30:
        raise SystemExit(f"--slurm-signal-delay {args.slurm_signal_delay}: a run needs at least 30 s to reach its "
                         f"next checkpoint and end; give 30 or more (default 120)")
    if args.launcher == "slurm" and args.slurm_time * 60 - args.slurm_signal_delay < MIN_SLURM_WORK_SECONDS:
        raise SystemExit(f"--slurm-time {args.slurm_time}: the time-out signal would come "
                         f"{args.slurm_time * 60 - args.slurm_signal_delay} s after a job starts, too soon for its run "
                         f"to load its dataset and reach a first checkpoint; give at least "
                         f"{math.ceil((MIN_SLURM_WORK_SECONDS + args.slurm_signal_delay) / 60)} minutes")
    if args.launcher == "slurm" and (args.slurm_poll < 1 or args.slurm_grace < 0):
        raise SystemExit(f"--slurm-poll {args.slurm_poll} --slurm-grace {args.slurm_grace}: give a poll of 1 s or "
                         f"more and a grace of 0 s or more (defaults 10 and 30)")
    specs = specs_of(args)
    try:
        states = {spec: status(spec, args.workdir, args.results_dir, args.iterations) for spec in specs}
    except ValueError as error:  # a record that fails the checks: say which file and row, run nothing
        raise SystemExit(f"error: {error}") from None
    if args.dry_run:
        for spec in specs:
            print(f"{states[spec]:>18}  {spec.name}")
        print(f"{sum(s == 'done' for s in states.values())}/{len(specs)} done")
        return 0
    if args.park:
        parked = [spec.name for spec in specs if states[spec] != "done" and park(spec, args.workdir, args.results_dir)]
        print(f"parked {len(parked)} runs in {args.results_dir}/<run>/in_progress/: {', '.join(parked) or '-'}")
        return 0
    todo = [spec for spec in specs if states[spec] != "done"]
    print(f"{len(specs) - len(todo)}/{len(specs)} runs done; {len(todo)} to run with {args.launcher}", flush=True)
    if not todo:  # nothing to launch (an empty job array only draws a warning from submitit)
        return 0
    queued = {}  # Slurm: job id -> run name of every job still queued or running
    if args.launcher == "local":
        results, at_once = local_results(todo, args), args.workers
    elif args.launcher == "slurm":
        results, at_once = slurm_results(todo, args, queued), min(args.slurm_parallelism, len(todo))
        signal.signal(signal.SIGTERM, interrupt)  # the jobs go on: say which, as on Ctrl-C
    else:
        results, at_once = submitit_results(todo, args), len(todo)
    start, seconds, failed = time.time(), [], 0
    try:
        for done, result in enumerate(results, 1):
            seconds.append(result["seconds"])
            failed += not result["ok"]
            report(result, done, len(todo), seconds, at_once, start)
    except KeyboardInterrupt:
        if not queued:
            raise SystemExit("sweep stopped; the runs it started ended with it, and the same command resumes them "
                             "from their checkpoints") from None
        arrays = " ".join(sorted({job_id.split("_")[0] for job_id in queued}))
        raise SystemExit(f"sweep stopped; {len(queued)} jobs still queued or running go on: {' '.join(queued)}. "
                         f"`scancel {arrays}` cancels them; the same command again waits for them and collects them, "
                         f"submitting none of them twice") from None
    print(f"{len(todo) - failed} finished, {failed} failed; `python results.py` writes RESULTS.md", flush=True)
    return 1 if failed else 0


def interrupt(signum, frame):
    raise KeyboardInterrupt  # SIGTERM: as Ctrl-C


def run_arguments(args: Args) -> tuple:
    """run_one's arguments after the spec."""
    return args.workdir, args.results_dir, args.iterations, args.eval_every, args.eval_episodes


def job_arguments(todo: list[Spec], args: Args) -> list[list]:
    """run_one's arguments after the spec, one list per argument, as submitit's map_array takes them."""
    return [[value] * len(todo) for value in run_arguments(args)]


def local_results(todo: list[Spec], args: Args):
    """Each run's result as it ends, args.workers runs at once on this machine."""
    with ThreadPoolExecutor(args.workers) as pool:
        for future in as_completed([pool.submit(run_one, spec, *run_arguments(args)) for spec in todo]):
            yield future.result()


def submitit_results(todo: list[Spec], args: Args):
    """submitit's local or debug executor: the path of a Slurm launch, on this machine."""
    import submitit

    cluster = {"submitit-local": "local", "submitit-debug": "debug"}[args.launcher]
    executor = submitit.AutoExecutor(folder=os.path.join(args.workdir, "logs", "submitit"), cluster=cluster)
    executor.update_parameters(timeout_min=args.slurm_time)
    jobs = executor.map_array(run_one, todo, *job_arguments(todo, args))
    print(f"submitted {len(jobs)} jobs, ids {', '.join(job.job_id for job in jobs)}; their logs: {executor.folder}",
          flush=True)
    names = {job.job_id: spec.name for job, spec in zip(jobs, todo)}
    for job in submitit.helpers.as_completed(jobs):
        try:
            yield job.result()
        except Exception as error:  # a job that ended without a result
            yield lost(names[job.job_id], job, f"{type(error).__name__}: {error}")


def lost(name: str, job, how: str) -> dict:
    """The result of a job that ended without one (killed, out of memory, cancelled, a lost node)."""
    tail = "".join((job.stderr() or "").splitlines(keepends=True)[-15:])
    return {"name": name, "ok": False, "seconds": 0.0, "tail": f"job {job.job_id} {how}\n{tail}"}


# ---------------------------------------------------------------------------------------------------
# Slurm: a job array of SlurmJob(run_one), watched with squeue (sacct, when the cluster has accounting, only adds
# the state of a job that squeue has forgotten), so that a sweep learns every job's end on any cluster

SLURM_ACTIVE = ("PENDING", "CONFIGURING", "RUNNING", "COMPLETING", "REQUEUED", "REQUEUE_FED", "REQUEUE_HOLD",
                "RESIZING", "SUSPENDED", "SIGNALING", "STAGE_OUT", "STOPPED", "SPECIAL_EXIT")
MIN_SLURM_WORK_SECONDS = 300  # from a job's start to its first checkpoint: loading the dataset, 1000 iterations


def slurm_states(job_ids: list[str]) -> dict[str, str] | None:
    """squeue's state of each array task of these jobs ("31_2": "RUNNING"), the ended ones it still remembers
    (MinJobAge) included; None if squeue could not answer."""
    arrays = sorted({job_id.split("_")[0] for job_id in job_ids})
    if not arrays:
        return {}
    result = subprocess.run(["squeue", "-h", "-r", "-t", "all", "-j", ",".join(arrays), "-o", "%i %T"],
                            capture_output=True, text=True)
    if result.returncode != 0:
        return {} if "Invalid job id" in result.stderr else None  # every one of them forgotten already
    return dict(line.split() for line in result.stdout.splitlines() if line.strip())


def accounting_state(job_id: str) -> str:
    """How sacct says a job ended, or "" where the cluster has no accounting."""
    result = subprocess.run(["sacct", "-n", "-X", "-P", "-j", job_id, "-o", "State,ExitCode"], capture_output=True,
                            text=True)
    lines = result.stdout.split()
    if result.returncode != 0 or not lines:
        return ""
    state, exit_code = lines[-1].split("|")
    return f"{state}, exit code {exit_code}"


def slurm_results(todo: list[Spec], args: Args, queued: dict):
    """Submit the runs that no queued or running job of an earlier sweep holds, then each run's result as its job
    ends, whatever the end. `queued` (job id -> run name) holds the jobs not ended yet."""
    import submitit

    folder = os.path.join(args.workdir, "logs", "submitit")
    registry_path = os.path.join(folder, "jobs.json")  # run name -> job id of every job a sweep here submitted
    registry = json.load(open(registry_path)) if os.path.exists(registry_path) else {}
    known = [registry[spec.name] for spec in todo if spec.name in registry]
    states = slurm_states(known) or {}
    jobs = {registry[s.name]: (s.name, submitit.SlurmJob(folder, registry[s.name])) for s in todo
            if states.get(registry.get(s.name)) in SLURM_ACTIVE}
    if jobs:
        print(f"{len(jobs)} runs are already queued or running, as jobs {', '.join(jobs)}: waiting for them "
              f"instead of submitting them again", flush=True)
    to_submit = [spec for spec in todo if spec.name not in {name for name, _ in jobs.values()}]
    if to_submit:
        executor = submitit.AutoExecutor(folder=folder, cluster="slurm", slurm_max_num_timeout=args.slurm_requeues)
        executor.update_parameters(
            slurm_partition=args.slurm_partition or None,
            timeout_min=args.slurm_time,
            cpus_per_task=args.slurm_cpus,
            slurm_array_parallelism=args.slurm_parallelism,
            slurm_signal_delay_s=args.slurm_signal_delay,
            **({"gpus_per_node": args.slurm_gpus} if args.slurm_gpus else {}),  # no --gpus-per-node=0
            **({"mem_gb": args.slurm_mem / 1024} if args.slurm_mem else {}),
        )
        submitted = executor.map_array(SlurmJob(args.slurm_signal_delay), to_submit, *job_arguments(to_submit, args))
        registry |= {spec.name: job.job_id for spec, job in zip(to_submit, submitted)}
        os.makedirs(folder, exist_ok=True)
        write_json_atomic(registry_path, registry)
        jobs |= {job.job_id: (spec.name, job) for spec, job in zip(to_submit, submitted)}
        array = submitted[0].job_id.split("_")[0]
        print(f"submitted {len(submitted)} jobs as array {array} ({', '.join(j.job_id for j in submitted)}); "
              f"their logs: {folder}; `squeue -j {array}` lists them, `scancel {array}` cancels them", flush=True)
    yield from watch(jobs, queued, args.slurm_poll, args.slurm_grace)


def watch(jobs: dict, queued: dict, poll_seconds: int, grace_seconds: int):
    """Each job's result as it ends (jobs: job id -> (run name, submitit job)), squeue asked every poll_seconds. A
    job that squeue no longer lists as queued or running, and that left no result within grace_seconds, is lost."""
    ended_since = {}
    queued |= {job_id: name for job_id, (name, _) in jobs.items()}
    while jobs:
        states = slurm_states(list(jobs))
        for job_id, (name, job) in list(jobs.items()):
            if job.paths.result_pickle.exists():
                del jobs[job_id], queued[job_id]
                try:
                    yield job.result()
                except Exception as error:  # run_one never raises: submitit itself gave up (requeued too often)
                    yield lost(name, job, f"ended with an error: {type(error).__name__}: {error}")
            elif states is not None and states.get(job_id) not in SLURM_ACTIVE:
                ended_since.setdefault(job_id, time.time())
                if time.time() - ended_since[job_id] > grace_seconds:
                    del jobs[job_id], queued[job_id]
                    state = states.get(job_id) or accounting_state(job_id) or "no longer known to squeue"
                    yield lost(name, job, f"ended without a result ({state}); its log's tail:")
            else:
                ended_since.pop(job_id, None)
        if jobs:
            time.sleep(poll_seconds)


def write_json_atomic(path: str, value):
    with open(f"{path}.tmp.{os.getpid()}", "w") as f:
        json.dump(value, f, indent=1)
    os.replace(f"{path}.tmp.{os.getpid()}", path)


if __name__ == "__main__":
    import tyro

    raise SystemExit(main(tyro.cli(Args)))
