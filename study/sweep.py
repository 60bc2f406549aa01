"""Run a grid of training runs, locally in parallel or on Slurm, and keep each finished run's record in results/.

    python study/sweep.py --suite tier1 --workers 2          # the paper's headline cases, 3 seeds
    python study/sweep.py --suite tier1 --dry-run            # the runs, and which are done
    python study/sweep.py --algorithms b3c --tasks hc-k1 --datasets m2 --alphas 1 8 --seeds 0   # an ad-hoc grid
    python study/sweep.py --suite tier2 --launcher slurm --slurm-partition cpu --slurm-time 600

Each run is a subprocess of b3c_coda.py or omiga_coda.py with one torch thread, under the run name the script
would choose (plus `__alpha<value>` off Table 2's alpha, `__obs_<convention>` off the raw observations). A
finished run is skipped, an unfinished one resumes from its checkpoint, and a failed one is reported with the
tail of its log while the rest go on. When a run finishes, its run.json, metrics.csv, args.md and dataset.json are
copied to results/<run>/ with its final actor (actor.pt, float32); a +CODA run also commits its returns under
the message ablations (messages.json) and its noise floor (noise_floor.json). A rerun (`--suite reruns`: a
committed run's setting and seed again, under the name plus `__rerun`, or `__rerun2` for a second time) is
recorded in results/reruns/<run>/ instead. `python study/report.py` then writes RESULTS.md from results/.
"""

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

from runs import read_metrics
from suites import PROTOCOL, ROOT, SCRIPTS, Spec, grid, suite, table_2_alphas

STUDY = os.path.dirname(os.path.abspath(__file__))  # this folder: a Slurm job imports the study's modules from it


STOPPED = 75  # record.STOPPED, the exit status of a run that SIGUSR2 stopped at a checkpoint (copied: no torch here)


def evaluations(folder: str) -> list[tuple[int, float, float, float]]:
    """The evaluations of a run's record (read_metrics checks every row); [] before the first."""
    if not os.path.exists(os.path.join(folder, "metrics.csv")) or not os.path.exists(os.path.join(folder, "run.json")):
        return []
    with open(os.path.join(folder, "run.json")) as f:
        args = json.load(f)["args"]
    return read_metrics(os.path.join(folder, "metrics.csv"), int(args["iterations"]), int(args["eval_every"]))


def trained(folder: str) -> int:
    """The iterations a run's metrics.csv has logged (its checkpoint's, once it resumes); 0 before the first row.
    A run evaluated every 5e4 has trained for a while before its first evaluation."""
    evaluations(folder)  # the rows are checked first
    path = os.path.join(folder, "metrics.csv")
    if not os.path.exists(path):
        return 0
    with open(path) as f:
        lines = f.read().splitlines()  # the header, then a row per logged iteration
    return int(lines[-1].split(",")[0]) if len(lines) > 1 else 0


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
    run_dir = os.path.join(workdir, "runs", spec.name)
    if finished(run_dir, iterations):
        return "trained"
    if trained_here := trained(run_dir):
        return f"partial ({trained_here:,})"
    parked_dir = os.path.join(spec.record(results_dir), "in_progress")
    if not (trained_parked := trained(parked_dir)):
        return "todo"
    with open(os.path.join(parked_dir, "run.json")) as f:  # it resumes only where the same dataset rolls out
        cpu = json.load(f)["starts"][-1]["cpu"]
    return f"parked ({trained_parked:,} on {cpu})"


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


@dataclass
class Args:
    suite: str | None = None
    """a named grid (tier1, tier2, tier3, obs, headline-1e6, full-1e6, omiga-full, b3c-partial, reruns,
    omiga-full-seeds, b3c-partial-seeds, omiga-partial, b3c-full, predator-prey, b3c-control, control-1e6,
    b3c-full-control, b3c-own-alpha, full-1e6-seed1; docs/study.md); or give the grid with the options below"""
    algorithms: tuple[str, ...] = ("b3c",)
    """algorithms of an ad-hoc grid: b3c, omiga, or another key of SCRIPTS in study/suites.py"""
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
        unknown = [a for a in args.algorithms if a not in SCRIPTS]
        if unknown:
            raise SystemExit(f"--algorithms {' '.join(unknown)}: not in SCRIPTS of study/suites.py "
                             f"({', '.join(SCRIPTS)}); a copy of an algorithm file is added there with one line")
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
    print(f"{len(todo) - failed} finished, {failed} failed; `python study/report.py` writes RESULTS.md", flush=True)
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

    study_importable()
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


def study_importable():
    """A job that submitit starts unpickles run_one's arguments (suites.Spec), so it must import the study's modules
    wherever it starts: this folder goes on the PYTHONPATH that it inherits (sbatch exports the environment)."""
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, (STUDY, os.environ.get("PYTHONPATH"))))


def lost(name: str, job, how: str) -> dict:
    """The result of a job that ended without one (killed, out of memory, cancelled, a lost node)."""
    tail = "".join((job.stderr() or "").splitlines(keepends=True)[-15:])
    return {"name": name, "ok": False, "seconds": 0.0, "tail": f"job {job.job_id} {how}\n{tail}"}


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
        study_importable()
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
