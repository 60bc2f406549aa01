"""The record of a training run, shared by b3c_coda.py and omiga_coda.py: nothing here teaches CODA.

A run lives in runs/<run>/: run.lock (one writer at a time), metrics.csv (one row every --log-every iterations,
an evaluation every --eval-every), model.pt (the actor at its latest evaluation), checkpoint.pt (everything a
resume needs), run.json (every argument, what was in effect, the dataset, and the machine and code of every
start), args.md, dataset.json, TensorBoard events and, with --track, a W&B run. Each logged row writes, in this
order, metrics.csv, model.pt (at evaluations) and checkpoint.pt, each atomically: a run killed between two writes
resumes from the previous checkpoint and writes the same rows again. SIGUSR2 (what Slurm sends ahead of a time
limit or a preemption, with sbatch --signal) ends the run right after its next checkpoint, exit status STOPPED.

Also here: the argument checks both scripts share, the device choice, the dataset as a script trains on it,
videos, the divergence check and the benchmark timer. This module imports neither algorithm file.
"""

import csv
import io
import json
import math
import os
import platform
import shlex
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import asdict

import numpy as np
import torch

import data
import envs

try:
    import fcntl  # the run lock; not on Windows, where a run folder is not guarded against a second writer
except ImportError:
    fcntl = None

# arguments a resumed run may change: they do not change what it computes (eval_only, messages, eval_output and
# attention_map were flags of the scripts before messages.py; checkpoints of that time still hold them)
CHANGEABLE_ON_RESUME = ("iterations", "threads", "device", "resume", "run_name", "log_every", "save_model",
                        "capture_video", "benchmark", "track", "wandb_project_name", "wandb_entity",
                        "eval_only", "messages", "eval_output", "attention_map")
STOPPED = 75  # the exit status of a run that SIGUSR2 stopped at a checkpoint: --resume continues it
INTERRUPTED = 130  # the exit status of a run that Ctrl-C stopped (128 + SIGINT, as a shell reports it)


# ---------------------------------------------------------------------------------------------------
# before a run starts


def check_arguments(args, problems: list[str]):
    """Stop with every bad argument, one line each: the algorithm's own `problems` and the shared checks. Runs
    before any work, so that no dataset is built for a run that cannot start."""
    for name in ("iterations", "batch_size", "learning_rate", "eval_every", "log_every", "hidden", "grad_clip"):
        if not getattr(args, name) > 0:
            problems.append(f"--{name.replace('_', '-')} {getattr(args, name)}: must be positive")
    if args.eval_episodes < 0:
        problems.append(f"--eval-episodes {args.eval_episodes}: must be positive (or 0 for the task's default)")
    if args.threads < 0:
        problems.append(f"--threads {args.threads}: must be positive (or 0 for torch's default)")
    if args.dataset_episodes is not None and args.dataset_episodes < 1:
        problems.append(f"--dataset-episodes {args.dataset_episodes}: must be at least 1 (or left out)")
    if not 0 <= args.gamma <= 1:
        problems.append(f"--gamma {args.gamma}: must lie in [0, 1]")
    if not 0 < args.tau <= 1:
        problems.append(f"--tau {args.tau}: must lie in (0, 1]")
    if args.comm and args.message_dim < 1:
        problems.append(f"--message-dim {args.message_dim}: must be at least 1 with communication (or use --no-comm)")
    if args.comm and (args.heads < 1 or args.message_dim % args.heads):
        problems.append(f"--heads {args.heads}: must be at least 1 and divide --message-dim {args.message_dim}")
    if args.self_only and not args.comm:
        problems.append("--self-only --no-comm: the control is the CODA actor with its attention masked; "
                        "drop --no-comm")
    try:
        data.check(args.task, args.dataset)  # the task is known and every behaviour policy the dataset needs exists
    except ValueError as error:
        problems.append(str(error))
    if problems:
        raise SystemExit("\n".join(f"error: {problem}" for problem in problems))


def set_up_torch(args):
    torch.backends.cudnn.deterministic = args.torch_deterministic
    if args.threads > 0:
        torch.set_num_threads(args.threads)


def choose_device(name: str) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available; use --device cpu")
    return torch.device(name)


def evaluation_episodes(requested: int, task: str) -> int:
    """--eval-episodes, where 0 means the task's default: 32 for MaMuJoCo, 100 for predator-prey."""
    return requested or (100 if task.startswith("pp-") else 32)


def default_run_name(script: str, args) -> str:
    """<prefix>_coda__<task>__<dataset>__<seed>; <prefix>__... with --no-comm, <prefix>_coda_self__... with
    --self-only. The prefix is the script's name without .py and _coda: b3c for b3c_coda.py, my_b3c for my_b3c.py."""
    prefix = script.removesuffix(".py").removesuffix("_coda")
    dataset = os.path.basename(os.path.normpath(args.dataset))
    variant = ("_coda" if args.comm else "") + ("_self" if args.self_only else "")
    return f"{prefix}{variant}__{args.task}__{dataset}__{args.seed}"


# ---------------------------------------------------------------------------------------------------
# the run


class Run:
    """runs/<run>/ of one training process: opened (locked, and with --resume its checkpoint read) before the
    dataset is loaded, started once the learner exists, then one log() per logged row and finish()."""

    def __init__(self, script: str, args, run_name: str):
        self.script, self.args = script, args
        self.dir = os.path.join("runs", run_name)
        self.created = not os.path.exists(self.dir)
        self.lock = hold_run_lock(self.dir)  # held until this process ends
        self.checkpoint_path, self.metrics_path = (os.path.join(self.dir, name) for name in ("checkpoint.pt",
                                                                                             "metrics.csv"))
        self.checkpoint = open_checkpoint(self.checkpoint_path, script, args)
        self.iteration = self.checkpoint["iteration"] if self.checkpoint else 0
        self.finished = self.iteration >= args.iterations
        self.stop_requested = False
        if hasattr(signal, "SIGUSR2"):  # not on Windows
            signal.signal(signal.SIGUSR2, self.request_stop)
        if self.finished:
            finish_run_record(self.dir, self.checkpoint["seconds"])  # in case the run was stopped just before it did
            print(f"{self.dir} is finished: its checkpoint is at iteration {self.iteration:,}")

    def load_dataset(self) -> data.Dataset:
        """--dataset for --task in --obs-convention (a published OMIGA file is always in omiga's); one line on
        error, leaving no run folder behind. Its info says whether this process rolled it out ("built")."""
        args = self.args
        try:
            dataset = data.load(args.task, args.dataset, args.dataset_episodes)
            return data.with_omiga_obs(dataset, args.task) if args.obs_convention == "omiga" else dataset
        except (ValueError, FileNotFoundError) as error:
            self.remove_if_empty()
            raise SystemExit(f"error: {error}") from None
        except KeyboardInterrupt:  # data.save writes a cache file whole or not at all: nothing half-built stays
            self.remove_if_empty()
            print(f"interrupted while the dataset was loaded or rolled out: nothing was cached or trained; "
                  f"`{resume_command(with_resume=False)}` starts again", file=sys.stderr)
            raise SystemExit(INTERRUPTED) from None

    def remove_if_empty(self):
        """The run folder this process created, before it holds anything but its lock."""
        if self.created:
            os.remove(os.path.join(self.dir, "run.lock"))
            os.rmdir(self.dir)

    def start(self, learner, buffer: data.ReplayBuffer, dataset_card: dict, in_effect: dict, dataset_built: bool,
              model: dict):
        """Resume the learner, the sampler and torch's generator from the checkpoint (if any) and write the
        record's first files. `model`: what model.pt holds besides the actor (its sizes, the observation
        convention, the dataset's mean return)."""
        self.learner, self.buffer, self.model = learner, buffer, model
        self.dataset_card = dataset_card
        header = ["iteration", "seconds", *learner.metrics, "eval_return_mean", "eval_return_std",
                  "normalized_score", "eval_discounted_return", "iterations_per_second"]
        self.rows, seconds_before = [header], 0.0
        if self.checkpoint is not None:
            if self.checkpoint["dataset"] != dataset_card:
                raise SystemExit(f"--resume {self.dir}: " + other_dataset(self.dir, self.checkpoint["dataset"],
                                                                          dataset_card))
            learner.load_state_dict(self.checkpoint["learner"])
            buffer.generator.set_state(self.checkpoint["sampler_rng"])
            torch.set_rng_state(self.checkpoint["torch_rng"])
            seconds_before = self.checkpoint["seconds"]
            self.rows = log_rows_up_to(self.metrics_path, header, self.iteration)  # later rows are written again
            print(f"resumed {self.dir} at iteration {self.iteration:,}")
            self.checkpoint = None  # its tensors are in the learner now
        args = self.args
        write_text_atomic(os.path.join(self.dir, "args.md"), "| argument | value |\n|---|---|\n" +
                          "".join(f"| {k} | {v} |\n" for k, v in asdict(args).items()))
        write_text_atomic(os.path.join(self.dir, "dataset.json"), json.dumps(dataset_card, indent=1))
        start_run_record(os.path.join(self.dir, "run.json"), self.script, args, in_effect, dataset_card,
                         self.iteration, dataset_built)
        self.wandb = start_wandb(args, self.dir, in_effect) if args.track else None
        # TensorBoard (`tensorboard --logdir runs`): the rows of metrics.csv; a resumed run drops the events past
        # its checkpoint (purge_step), which it writes again
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(self.dir, purge_step=self.iteration + 1 if self.iteration else None)
        if not self.iteration:  # the arguments as typed, then what was in effect, as CleanRL writes them
            rows = [*asdict(args).items(), *((f"in effect: {k}", v) for k, v in in_effect.items())]
            table = "".join(f"|{k}|{v}|\n" for k, v in rows)
            self.writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
        self.start_time, self.start_iteration = time.time() - seconds_before, self.iteration
        self.this_start = time.time()
        self.window_start, self.window, self.totals = time.time(), 0, {}
        self.saved_iteration = self.iteration  # that of the latest checkpoint, for the divergence message
        self.interrupted = False
        signal.signal(signal.SIGINT, self.request_interrupt)  # Ctrl-C: stop at the next iteration, never mid-write

    def request_interrupt(self, signum, frame):
        if self.interrupted:  # a second Ctrl-C: at once
            raise KeyboardInterrupt
        self.interrupted = True
        print("\nCtrl-C: stopping after this iteration (Ctrl-C again to stop at once)", file=sys.stderr, flush=True)

    def last_checkpoint(self) -> str:
        if not self.saved_iteration:
            return "there is no checkpoint yet"
        return f"the last good checkpoint is {self.checkpoint_path} (iteration {self.saved_iteration:,})"

    def add(self, iteration: int, metrics: dict) -> bool:
        """Sum an iteration's metrics (on the device: no host sync per iteration). On a row to log (every
        --log-every, and at evaluations), also check them for divergence, print the progress line, and return
        True. After Ctrl-C it ends the run with one line: where the last checkpoint is, and what continues it."""
        if self.interrupted:
            self.writer.close()
            print(f"interrupted at iteration {iteration:,}: {self.last_checkpoint()}; "
                  f"`{resume_command(with_resume=bool(self.saved_iteration))}` continues"
                  + (" from it" if self.saved_iteration else ""), file=sys.stderr)
            raise SystemExit(INTERRUPTED)
        for k, v in metrics.items():
            self.totals[k] = self.totals.get(k, 0.0) + v
        self.window += 1
        if iteration % self.args.log_every and not self.evaluates(iteration):
            return False
        self.means = {k: (v / self.window).item() for k, v in self.totals.items()}
        stop_if_diverged(self.means, self.learner.networks, iteration, self.checkpoint_path, self.saved_iteration)
        now = time.time()
        self.speed = self.window / (now - self.window_start)
        left = (self.args.iterations - iteration) * (now - self.this_start) / (iteration - self.start_iteration)
        losses = "  ".join(f"{k} {v:.4g}" for k, v in self.means.items())
        print(f"iteration {iteration:>8,}/{self.args.iterations:,}  {losses}  {self.speed:.1f} it/s  "
              f"{format_duration(left)} left", flush=True)
        return True

    def evaluates(self, iteration: int) -> bool:
        return iteration % self.args.eval_every == 0 or iteration == self.args.iterations

    def log(self, iteration: int, evaluation: tuple[float, float, float] | None, frames: list | None = None):
        """Write the row add() opened: metrics.csv, TensorBoard, W&B, model.pt (at evaluations), checkpoint.pt.
        `evaluation`: evaluate()'s return mean and std and its mean discounted return-to-go."""
        means, speed, now = self.means, self.speed, time.time()
        scores = ["", "", "", ""]
        if evaluation is not None:
            mean, std, discounted = evaluation
            scores = [mean, std, mean / self.buffer.return_mean, discounted]  # normalised: / dataset mean return
            print(f"iteration {iteration:>8,}  eval return {mean:.1f} +- {std:.1f}  normalised score "
                  f"{scores[2]:.3f}", flush=True)
        if frames:
            write_video(os.path.join(self.dir, "videos", f"iteration_{iteration}.mp4"), frames, self.args.task)
        self.rows.append([iteration, round(now - self.start_time, 1), *(means[k] for k in self.learner.metrics),
                          *scores, round(speed, 1)])
        self.write_or_stop(write_rows_atomic, self.metrics_path, self.rows)
        scalars = {f"{'losses' if k.endswith('_loss') else 'values'}/{k}": means[k] for k in self.learner.metrics}
        scalars["charts/SPS"] = speed
        if evaluation is not None:
            scalars |= {"eval/return": scores[0], "eval/normalized_score": scores[2],
                        "eval/discounted_return": scores[3]}  # beside values/q_*: how far the critic overestimates
        for tag, value in scalars.items():
            self.writer.add_scalar(tag, value, iteration)
        self.writer.flush()  # before the checkpoint: a resume never loses an event of a row it keeps
        if self.wandb is not None:
            self.wandb.log(scalars, step=iteration)
        if evaluation is not None and self.args.save_model:
            self.write_or_stop(save_model, os.path.join(self.dir, "model.pt"), self.script, self.learner.actor,
                               self.args, self.model, iteration)
        self.write_or_stop(save_atomic, {"script": self.script, "args": asdict(self.args), "dataset": self.dataset_card,
                     "learner": self.learner.state_dict(), "sampler_rng": self.buffer.generator.get_state(),
                     "torch_rng": torch.get_rng_state(), "iteration": iteration,
                     "seconds": time.time() - self.start_time}, self.checkpoint_path)  # a stop loses < --log-every
        self.saved_iteration = iteration
        self.totals, self.window, self.window_start = {}, 0, time.time()
        if self.stop_requested and iteration < self.args.iterations:  # at the last one, finish() follows
            print(f"stopped by SIGUSR2 at iteration {iteration:,}, after its checkpoint; --resume continues",
                  flush=True)
            raise SystemExit(STOPPED)

    def write_or_stop(self, write, *arguments):
        """write(*arguments), the last argument naming the file; where it fails (a full disk, a quota), the run ends
        with one line: what could not be written, the last good checkpoint, and what continues the run. The atomic
        writers leave no temporary file."""
        try:
            write(*arguments)
        except (OSError, RuntimeError) as error:  # torch.save reports a full disk as a RuntimeError
            path = arguments[-1] if isinstance(arguments[-1], str) else arguments[0]
            reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            raise SystemExit(f"could not write {path} ({reason}; is the disk full?): {self.last_checkpoint()}; "
                             f"free some space, then `{resume_command(with_resume=bool(self.saved_iteration))}` "
                             f"continues") from None

    def request_stop(self, signum, frame):
        """SIGUSR2: stop at the next checkpoint (a stop there loses nothing and keeps every row as it would be)."""
        self.stop_requested = True

    def finish(self):
        self.writer.close()
        finish_run_record(self.dir, time.time() - self.start_time)
        if self.wandb is not None:
            self.wandb.finish()


def format_duration(seconds: float) -> str:
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{minutes} min"


def hold_run_lock(run_dir: str):
    """One writer per run folder: an exclusive OS lock on runs/<run>/run.lock, held until the process ends (the
    OS releases it even on SIGKILL). A second process on the run exits at once, naming the holder's PID."""
    os.makedirs(run_dir, exist_ok=True)
    lock = open(os.path.join(run_dir, "run.lock"), "a+")
    if fcntl is not None:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            raise SystemExit(f"{run_dir} is in use by process {lock.read().strip() or '(unknown)'}; wait for it to "
                             f"end or stop it, or choose another --run-name") from None
    lock.truncate(0)
    lock.write(f"{os.getpid()}\n")
    lock.flush()
    return lock


def save_model(path: str, script: str, actor, args, model: dict, iteration: int):
    """model.pt: the actor, the arguments it was trained with, and `model`, what evaluating it needs (its sizes,
    the observation convention, the dataset's mean return); messages.load_actor reads it back."""
    save_atomic({"script": script, "actor": actor.state_dict(), "args": asdict(args), **model,
                 "iteration": iteration}, path)


def load_file(path: str, what: str, script: str | None = None) -> dict:
    """A model.pt or checkpoint.pt as data: weights_only=True runs no code a crafted file holds. One line on
    any failure, naming the file. With `script`, a file another script wrote is refused."""
    if not os.path.isfile(path):
        raise SystemExit(f"{path}: no such file")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # damaged zip, truncated file, or a pickle that asks to run code
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        if reason.startswith("Weights only load failed"):
            reason = "it holds objects other than tensors and plain values; refused without loading them"
        raise SystemExit(f"{path}: not a readable {what} ({reason})") from None
    written_by = saved.get("script") if isinstance(saved, dict) else None
    if not (isinstance(written_by, str) and written_by.endswith(".py") and written_by == os.path.basename(written_by)):
        raise SystemExit(f"{path}: not a {what} written by a training script (b3c_coda.py, omiga_coda.py or a copy)")
    if script is not None and saved["script"] != script:
        raise SystemExit(f"{path} was trained by {saved['script']}: use it with {saved['script']}")
    return saved


def open_checkpoint(path: str, script: str, args) -> dict | None:
    """With --resume, the checkpoint of the same run (every argument that changes the result as stored, and
    --iterations no lower than the checkpoint's); without, None, refusing to overwrite an earlier run."""
    if not args.resume:
        if os.path.exists(path):
            raise SystemExit(f"{os.path.dirname(path)} already holds a run ({path}): continue it with --resume, or "
                             f"choose another --run-name")
        return None
    if not os.path.exists(path):
        raise SystemExit(f"--resume: no checkpoint at {path}; run once without --resume first")
    checkpoint = load_file(path, "checkpoint.pt", script)
    given = asdict(args)
    differences = [f"--{k.replace('_', '-')} {given[k]} (the run has {v})" for k, v in checkpoint["args"].items()
                   if k not in CHANGEABLE_ON_RESUME and given.get(k) != v]
    if args.iterations < checkpoint["iteration"]:
        differences.append(f"--iterations {args.iterations} (the checkpoint is at {checkpoint['iteration']})")
    if differences:
        raise SystemExit(f"--resume {path}: not the same run: " + "; ".join(differences))
    return checkpoint


def git(*command) -> str:
    root = os.path.dirname(os.path.abspath(__file__))
    return subprocess.run(["git", "-C", root, *command], capture_output=True, text=True, timeout=30).stdout.strip()


def machine_and_code() -> dict:
    """What produced a run's numbers: package versions, the code's commit, the CPU and its vector extensions
    (a dataset rolled out on another CPU's kernels can differ)."""
    import gymnasium
    import mujoco

    try:
        commit, changed = git("rev-parse", "HEAD") or None, git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):  # no git, or not a clone
        commit, changed = None, ""
    cpu, flags = platform.machine(), []
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            lines = f.read().splitlines()
        cpu = next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), cpu)
        flags = next((line.split(":", 1)[1].split() for line in lines if line.startswith(("flags", "Features"))), [])
    vector = sorted(f for f in set(flags) if f.startswith(("sse", "ssse", "avx", "fma", "f16c", "amx", "asimd", "sve")))
    return {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "mujoco": mujoco.__version__, "gymnasium": gymnasium.__version__, "commit": commit,
            "uncommitted_changes": bool(changed), "cpu": cpu, "vector_extensions": vector,
            "threads": torch.get_num_threads()}


def other_dataset(run_dir: str, trained_on: dict, here: dict) -> str:
    """Why a run cannot resume on this machine's dataset: each statistic that differs, the CPU the run trained
    on and this one, and the two ways on."""
    differences = "; ".join(f"{key} {here.get(key)} (the run's {trained_on.get(key)})" for key in trained_on | here
                            if trained_on.get(key) != here.get(key))
    cpus = ""
    if os.path.exists(os.path.join(run_dir, "run.json")):
        with open(os.path.join(run_dir, "run.json")) as f:
            cpus = f" It trained on {json.load(f)['starts'][-1]['cpu']}; this machine is {machine_and_code()['cpu']}."
    return (f"this machine's rollout of {here['task']} {here['dataset']} differs from the one the run trained on: "
            f"{differences}.{cpus} Another CPU's kernels (an Intel Xeon's against an AMD EPYC's) roll out other "
            f"samples of the same policies: resume the run on a CPU like the one it started on, or delete "
            f"{run_dir} (and a parked copy, results/<run>/in_progress/) to train it again on this dataset")


def start_run_record(path: str, script: str, args, in_effect: dict, dataset_card: dict, start_iteration: int,
                     dataset_built: bool):
    """run.json: every argument, what was in effect, the dataset, and for every start (the first and each
    resume) the machine, the code and whether it rolled the dataset out; "finished" once the last evaluation is
    written."""
    record = {"script": script, "args": asdict(args), "in_effect": in_effect, "dataset": dataset_card, "starts": [],
              "finished": False}
    if start_iteration and os.path.exists(path):
        with open(path) as f:
            record["starts"] = json.load(f)["starts"]
    record["starts"].append({"iteration": start_iteration, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                             "dataset_built": dataset_built, **machine_and_code()})
    write_text_atomic(path, json.dumps(record, indent=1))


def finish_run_record(run_dir: str, seconds: float):
    """Mark run.json finished, with the final evaluation of metrics.csv."""
    with open(os.path.join(run_dir, "run.json")) as f:
        record = json.load(f)
    with open(os.path.join(run_dir, "metrics.csv"), newline="") as f:
        final = [row for row in csv.DictReader(f) if row["eval_return_mean"]][-1]
    record |= {"finished": True, "iterations": int(final["iteration"]), "seconds": round(seconds, 1),
               "final_evaluation": {k: float(final[k]) for k in ("eval_return_mean", "eval_return_std",
                                                                   "normalized_score")}}
    write_text_atomic(os.path.join(run_dir, "run.json"), json.dumps(record, indent=1))


def write_text_atomic(path: str, text: str):
    """Write to a temporary file of this process, then rename it: a reader never sees half a file."""
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        with open(tmp, "w", newline="") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        remove_quietly(tmp)
        raise


def write_rows_atomic(path: str, rows: list[list]):
    buffer = io.StringIO()
    csv.writer(buffer).writerows(rows)
    write_text_atomic(path, buffer.getvalue())


def save_atomic(obj, path):
    tmp = f"{path}.tmp.{os.getpid()}"
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:  # a full disk or Ctrl-C mid-write: the previous file stays, and no half of the new one
        remove_quietly(tmp)
        raise


def remove_quietly(path: str):
    try:
        os.remove(path)
    except OSError:
        pass


def resume_command(with_resume: bool = True) -> str:
    """The command this process was started with (the script and its arguments), with --resume added."""
    argv = [os.path.relpath(sys.argv[0]) if os.path.isabs(sys.argv[0]) else sys.argv[0], *sys.argv[1:]]
    if with_resume and "--resume" not in argv:
        argv.append("--resume")
    return "python " + shlex.join(argv)


def log_rows_up_to(path: str, header: list[str], last: int) -> list[list]:
    """On resume, the rows of metrics.csv up to the checkpoint's iteration (those after it are written again)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if rows and rows[0] == [column for column in header if column != "eval_discounted_return"]:
        at = header.index("eval_discounted_return")  # a run started before the column: its rows get it empty
        rows = [header] + [row[:at] + [""] + row[at:] for row in rows[1:]]
    if not rows or rows[0] != header:
        raise SystemExit(f"--resume: {path} does not start with the header {','.join(header)}")
    return rows[:1] + [row for row in rows[1:] if int(row[0]) <= last]


def write_video(path: str, frames: list, task: str):
    """An mp4 of RGB frames at the task's frame rate (imageio with its ffmpeg plugin)."""
    import imageio.v2 as imageio

    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}.mp4"
    imageio.mimwrite(tmp, frames, fps=envs.make(task, 1).fps, macro_block_size=1)
    os.replace(tmp, path)
    print(f"wrote {path} ({len(frames)} frames)")


def start_wandb(args, run_dir: str, in_effect: dict):
    """--track: a W&B run named as the run folder, with every argument (as typed, and what was in effect under
    "in_effect") as its config; its id is kept in runs/<run>/wandb_id, so that --resume continues the same W&B
    run (which keeps the rows it already has)."""
    import wandb

    id_path = os.path.join(run_dir, "wandb_id")
    if os.path.exists(id_path):
        with open(id_path) as f:
            run_id = f.read().strip()
    else:
        run_id = uuid.uuid4().hex[:12]
        write_text_atomic(id_path, run_id + "\n")
    return wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, name=os.path.basename(run_dir),
                      id=run_id, resume="allow", config=asdict(args) | {"in_effect": in_effect}, dir=run_dir,
                      save_code=True)


def stop_if_diverged(means: dict, networks, iteration: int, checkpoint_path: str, checkpoint_iteration: int):
    """Stop the run with one message when a logged loss or a weight is NaN or inf, before anything is saved."""
    bad = [name for name, value in means.items() if not math.isfinite(value)]
    if not bad and all(torch.isfinite(p).all() for network in networks for p in network.parameters()):
        return
    last = (f"the last good checkpoint is {checkpoint_path} (iteration {checkpoint_iteration})" if checkpoint_iteration
            else "no checkpoint was written")
    raise SystemExit(f"training diverged at iteration {iteration}: {', '.join(bad) or 'the weights'} not finite; "
                     f"{last}. Try a smaller --learning-rate.")


def benchmark(args, make_learner, iterations=300):
    """--benchmark: the update alone (sampling + one training iteration) at the task's sizes, on random data.
    `make_learner(args, n_agents, obs_dim, act_dim, state_dim, device, buffer)` builds the algorithm's learner."""
    device = choose_device(args.device)
    torch.manual_seed(args.seed)
    env = envs.make(args.task, 1)
    dataset = data.random_dataset(args.task, episodes=100, episode_length=1000, seed=args.seed)
    buffer = data.ReplayBuffer(dataset, device)
    learner, _ = make_learner(args, env.n_agents, env.obs_dim, env.act_dim, env.state_dim, device, buffer)
    for _ in range(30):  # warm-up
        learner.update(buffer.sample(args.batch_size))
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(iterations):
        metrics = learner.update(buffer.sample(args.batch_size))
    next(iter(metrics.values())).item()  # waits for the device
    seconds = time.perf_counter() - start
    print(f"benchmark {args.task} comm={args.comm} device={device} "
          f"threads={torch.get_num_threads()}: {iterations / seconds:.1f} iterations/s")
