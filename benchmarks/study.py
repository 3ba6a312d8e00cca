"""The data-efficiency study: tasks × arms (strategies) × seeds, each run one job, every checkpoint re-evaluated.

What it does (nothing else):
  1. reads a study config (YAML, `configs/study.yaml`; `StudyConfig` below) and validates it before anything runs:
     each task names a preset of that task, each arm a registered strategy (`name` or `name:field=value,...`, as
     `dagger_vs_bc.py` takes them) with optional overrides of the preset (e.g. `--train.mode=residual`);
  2. runs every (task, arm, seed) as an independent job through submitit (`executor`: `local` processes, `slurm`
     for a cluster, `debug` in this process): the loop `lerobot-dagger run` in `<out>/runs/<task>/<arm>/seed<S>`,
     then every round's checkpoint evaluated on `reeval_episodes` held-out seeds (`eval_seeds(seed, N)`, the same
     scenes for every arm of a seed), cached in the run's `reeval_<N>.jsonl`. Round 0 does not depend on the
     strategy, so a first wave of jobs makes it once per (task, seed) in `<out>/runs/<task>/round0/seed<S>`
     (re-evaluated there too) and every arm whose overrides leave round 0 alone (`loop.ROUND0_MAY_DIFFER`) starts
     from a copy of it (`round0_from`); an arm whose overrides change it runs its own;
  3. keeps a record of every finished job in `results_dir` (`<task>/<arm>/seed<S>.json`: its CSV rows, wall time,
     the versions it ran with and the job's resolved run config; small files, meant to be committed, so that the
     study accumulates across machines and sessions): a job whose record matches its config today is not run
     again, a record made with another config (a preset or strategy changed since) is stale and its job runs again
     (the changed fields printed); an unfinished job continues its run (`--resume=true`) and re-uses the
     evaluations already cached;
  4. runs the jobs selected with `--tasks` / `--arms` / `--seeds` (default: all; none with `--report-only`), and
     the shared round-0 jobs those need, then writes from every record found (a partial study says which jobs it
     lacks), into `results_dir` beside them: `study.csv` (a row per checkpoint), `study_<task>.png` (success against
     cumulative expert labels, expert cost and context switches; one line per arm, the mean over seeds with a band
     from the lowest to the highest seed) and `study.md` (the table and the study's goals judged from the same rows,
     `study_goals`); with `--readme FILE` that text replaces what stands between `<!-- study-table:start -->` and
     `<!-- study-table:end -->` there.

Why submitit: the same `submit` / `result` calls run a job as a local process, in this process or as a SLURM job
(one `AutoExecutor`, arrays with a parallelism limit), with the job's output and pickled result in a folder on
disk; Ray would need a running cluster and its own scheduler for what is here a set of independent jobs.

Usage:
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/study.py --config configs/study.yaml [--readme README.md] \
        [--tasks transfer_cube] [--arms bc hg_dagger] [--seeds 0] [--report-only]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

EXECUTORS = ("local", "slurm", "debug")
TABLE_START, TABLE_END = "<!-- study-table:start -->", "<!-- study-table:end -->"
#: The name of the shared round-0 runs (not an arm: their rows are not the study's).
ROUND0 = "round0"
#: CSV columns: one row per checkpoint (counts are cumulative over the run's rounds).
COLUMNS = ("task", "arm", "strategy", "seed", "round", "expert_labels", "expert_cost", "expert_steps",
           "context_switches", "interventions", "success_rate", "success_ci_low", "success_ci_high",
           "n_eval_episodes", "job_seconds", "checkpoint")
#: Run-config fields a job's results do not depend on (where it runs and with how many processes).
NOT_RESULTS = ("output_dir", "round0_from", "resume", "resume_force", "eval.num_envs", "eval.device",
               "collection.num_envs", "collection.viz", "train.num_workers", "policy.device")
#: x axes of the plots: CSV column → axis label.
AXES = {"expert_labels": "cumulative expert labels", "expert_cost": "cumulative expert cost",
        "context_switches": "cumulative context switches"}


@dataclass
class StudyArm:
    """One line of the study: a strategy and the preset overrides it needs."""

    # The arm's name in the CSV, plots and table (unique in the study).
    name: str = ""
    # `name` or `name:field=value,...` of a registered strategy (`lerobot_dagger.strategies`).
    strategy: str = ""
    # draccus overrides of the task preset for this arm only, e.g. ["--train.mode=residual"].
    overrides: list[str] = field(default_factory=list)


@dataclass
class SlurmSettings:
    """Parameters of `executor: slurm` (submitit's `slurm_*` parameters)."""

    # SLURM partition (None: the cluster's default).
    partition: str | None = None
    # CPU cores of one job.
    cpus_per_task: int = 2
    # GPUs of one job (0: CPU presets).
    gpus_per_node: int = 0


@dataclass
class StudyConfig:
    """A study: every (task, arm, seed) is one job."""

    # Folder of the study's runs, job logs and outputs.
    output_dir: str = "outputs/study"
    # Folder of the finished jobs' records (`<task>/<arm>/seed<S>.json`) and of the outputs made from them (CSV,
    # plots, table); empty: `<output_dir>/results`.
    results_dir: str = ""
    # Task → its preset (a `lerobot-dagger run` YAML config of that task).
    tasks: dict[str, str] = field(default_factory=dict)
    # The strategies compared on every task.
    arms: list[StudyArm] = field(default_factory=list)
    # Run seeds (demos, rollouts, training and held-out evaluation seeds follow each).
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    # draccus overrides of every preset, for every arm (the budget: e.g. ["--initial_demos=10", "--rounds=4"]).
    overrides: list[str] = field(default_factory=list)
    # Held-out episodes every checkpoint is re-evaluated on.
    reeval_episodes: int = 200
    # Env processes of a re-evaluation (results do not depend on it).
    reeval_envs: int = 1
    # torch intra-op threads of a job.
    threads: int = 1
    # "local" (a process per job), "slurm" (a SLURM job per job) or "debug" (jobs run in this process).
    executor: str = "local"
    # Jobs at once (local: per wave; slurm: the array's parallelism).
    parallel: int = 2
    # Wall-time limit of one job (minutes; submitit stops a job past it, a rerun of the study resumes it).
    job_timeout_min: int = 24 * 60
    # SLURM parameters (executor "slurm").
    slurm: SlurmSettings = field(default_factory=SlurmSettings)

    def validate(self) -> None:
        """Refuse an unknown task or strategy, a preset of another task, duplicate names or bad counts, naming the
        bad value and what was expected."""
        from lerobot_dagger.envs import TASKS
        from lerobot_dagger.errors import ConfigError
        from lerobot_dagger.loop import load_config
        from lerobot_dagger.strategies import strategy_from_spec

        if not self.tasks:
            raise ConfigError(f"study.tasks is empty; expected task → preset entries for some of {sorted(TASKS)}")
        for task, preset in self.tasks.items():
            if task not in TASKS:
                raise ConfigError(f"Unknown task {task!r} in study.tasks; expected one of {sorted(TASKS)}")
            if not Path(preset).is_file():
                raise ConfigError(f"study.tasks.{task}={preset!r} is not a file; expected a preset (YAML / JSON)")
            cfg = load_config(Path(preset), self.overrides)
            if cfg.scene.task != task:
                raise ConfigError(f"study.tasks.{task}={preset!r} is a {cfg.scene.task!r} preset; expected {task!r}")
        if not self.arms:
            raise ConfigError("study.arms is empty; expected at least one {name, strategy} entry")
        names = [arm.name for arm in self.arms]
        if len(set(names)) != len(names) or not all(names) or ROUND0 in names:
            raise ConfigError(f"study.arms names {names} are invalid; expected unique, non-empty names other than "
                              f"{ROUND0!r} (the shared round 0's)")
        for arm in self.arms:
            strategy_from_spec(arm.strategy)  # an unknown strategy or field is refused here
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or any(
                not isinstance(s, int) or s < 0 for s in self.seeds):
            raise ConfigError(f"study.seeds={self.seeds!r} is invalid; expected distinct integers >= 0")
        for name in ("reeval_episodes", "reeval_envs", "threads", "parallel", "job_timeout_min"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"study.{name}={value!r} is invalid; expected an integer >= 1")
        if self.executor not in EXECUTORS:
            raise ConfigError(f"study.executor={self.executor!r} is invalid; expected one of {list(EXECUTORS)}")


@dataclass(frozen=True)
class Job:
    """One (task, arm, seed) run: everything the job needs, picklable."""

    task: str
    preset: str
    arm: str
    strategy: str
    overrides: tuple[str, ...]
    seed: int
    run_dir: str
    reeval_episodes: int
    reeval_envs: int
    threads: int
    # Where the job's record is written when it finishes (`<run_dir>/job.json` for a shared round 0).
    record: str = ""
    # The shared round-0 run this job's run starts from (None: it runs its own round 0).
    round0_from: str | None = None

    def run_config(self):
        """The job's `RunConfig`: its preset with its seed, overrides and strategy, writing to `run_dir`, its round 0
        copied from `round0_from` (as its run's `config.json` says, so that a killed job resumes)."""
        from lerobot_dagger.loop import load_config
        from lerobot_dagger.strategies import strategy_from_spec

        cfg = load_config(Path(self.preset), [f"--output_dir={self.run_dir}", f"--seed={self.seed}", *self.overrides])
        cfg.strategy = strategy_from_spec(self.strategy, cfg.strategy)
        cfg.round0_from = None if self.round0_from is None else Path(self.round0_from)
        return cfg

    def config(self) -> dict:
        """What the job's results depend on: its run config (encoded, without the fields of where and how fast it
        runs, `NOT_RESULTS`) and its re-evaluation's episode count."""
        from lerobot_dagger.loop import encode_config

        return {"run": results_fields(encode_config(self.run_config())), "reeval_episodes": self.reeval_episodes}


def results_fields(encoded: dict) -> dict:
    """An encoded run config without its `NOT_RESULTS` fields (a copy)."""
    encoded = json.loads(json.dumps(encoded))
    for dotted in NOT_RESULTS:
        *parents, leaf = dotted.split(".")
        node = encoded
        for key in parents:
            node = node.get(key, {})
        node.pop(leaf, None)
    return encoded


def as_read_today(config: dict) -> dict:
    """A record's `config` as this version reads it (`loop.read_today`: fields added since are no change)."""
    from lerobot_dagger.loop import read_today

    return config | {"run": results_fields(read_today(config["run"]))}


def load_study(path: Path) -> StudyConfig:
    import draccus

    with draccus.config_type("json" if path.suffix == ".json" else "yaml"):
        return draccus.parse(StudyConfig, config_path=path, args=[])


def results_dir(study: StudyConfig) -> Path:
    return Path(study.results_dir) if study.results_dir else Path(study.output_dir) / "results"


def study_jobs(study: StudyConfig) -> tuple[list[Job], list[Job]]:
    """The shared round-0 jobs (one per task and seed, where an arm uses it) and every (task, arm, seed) job, in
    that order; an arm's job starts from its task and seed's round 0 when its overrides leave round 0 alone."""
    from lerobot_dagger.loop import ROUND0_MAY_DIFFER, config_changes, encode_config, load_config

    out, records = Path(study.output_dir), results_dir(study)
    round0_jobs, jobs = [], []
    for task, preset in study.tasks.items():
        shared = (*study.overrides, "--rounds=0")
        base = encode_config(load_config(Path(preset), list(shared)))
        same = {overrides: not config_changes(base, encode_config(load_config(
            Path(preset), [*study.overrides, *overrides])), ROUND0_MAY_DIFFER)
            for overrides in {tuple(arm.overrides) for arm in study.arms}}  # one parse per distinct override list
        sharing = {arm.name for arm in study.arms if same[tuple(arm.overrides)]}
        round0 = {seed: out / "runs" / task / ROUND0 / f"seed{seed}" for seed in study.seeds}
        if sharing:
            round0_jobs += [Job(task, preset, ROUND0, "bc", shared, seed, str(round0[seed]), study.reeval_episodes,
                                study.reeval_envs, study.threads, str(round0[seed] / "job.json"))
                            for seed in study.seeds]
        jobs += [Job(task, preset, arm.name, arm.strategy, (*study.overrides, *arm.overrides), seed,
                     str(out / "runs" / task / arm.name / f"seed{seed}"), study.reeval_episodes, study.reeval_envs,
                     study.threads, str(records / task / arm.name / f"seed{seed}.json"),
                     str(round0[seed]) if arm.name in sharing else None)
                 for arm in study.arms for seed in study.seeds]
    return round0_jobs, jobs


def record_status(job: Job) -> tuple[str, str]:
    """("missing" | "stale" | "done", why): whether `job.record` holds this job's results as configured today."""
    from lerobot_dagger.loop import config_changes

    path = Path(job.record)
    if not path.exists():
        return "missing", f"no record at {path}"
    record = json.loads(path.read_text())
    changes = config_changes(as_read_today(record["config"]), job.config(), may_change=())
    if changes:
        return "stale", f"{path} was made with another config: " + "; ".join(changes)
    return "done", str(path)


def versions() -> dict:
    """What a record ran with: the repository's commit (None outside a git checkout), LeRobot's and torch's."""
    from importlib.metadata import version

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                                cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    return {"commit": commit, "lerobot": version("lerobot"), "torch": version("torch")}


def set_aside_other_run(out: Path, cfg) -> None:
    """Move a run folder made with another config than `cfg` (a stale record's run, which the loop would refuse to
    resume) to `<out>.stale`, replacing an older one there; a run that `cfg` may resume stays."""
    import shutil

    from lerobot_dagger.loop import RESUME_MAY_CHANGE, config_changes, encode_config, saved_config

    if not (out / "config.json").exists():
        return
    changes = config_changes(saved_config(out / "config.json"), encode_config(cfg), RESUME_MAY_CHANGE)
    if changes:
        stale = out.with_name(out.name + ".stale")
        shutil.rmtree(stale, ignore_errors=True)
        out.rename(stale)
        print(f"study: {out} was run with another config ({'; '.join(changes)}); moved to {stale}", flush=True)


def run_job(job: Job) -> list[dict]:
    """Run (or resume) the job's loop, re-evaluate each round's checkpoint; its CSV rows. Writes its record last."""
    import torch

    from lerobot_dagger.config import EvalSettings
    from lerobot_dagger.loop import run
    from lerobot_dagger.provenance import atomic_write_bytes
    from lerobot_dagger.reevaluation import reevaluate_run

    torch.set_num_threads(job.threads)
    out = Path(job.run_dir)
    t0 = time.perf_counter()
    cfg = job.run_config()
    set_aside_other_run(out, cfg)
    cfg.resume = out.exists()
    run(cfg)
    rows, totals = [], dict.fromkeys(("expert_steps", "context_switches", "interventions"), 0)
    settings = EvalSettings(episodes=job.reeval_episodes, num_envs=job.reeval_envs)
    for m in reevaluate_run(out, cfg.scene, settings, seed=job.seed):
        for key, source in (("expert_steps", "expert_time_steps"), ("context_switches", "context_switches"),
                            ("interventions", "interventions")):
            totals[key] += m.get(source) or 0
        rows.append({"task": job.task, "arm": job.arm, "strategy": job.strategy, "seed": job.seed,
                     "round": m["round"], "expert_labels": m["cumulative_expert_labels"],
                     "expert_cost": round(m["cumulative_expert_cost"], 3), **totals,
                     **{k: m[k] for k in ("success_rate", "success_ci_low", "success_ci_high", "n_eval_episodes")},
                     "checkpoint": m["checkpoint"]})
    record = Path(job.record)
    record.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(record, json.dumps({"job": asdict(job), "rows": rows,
                                           "seconds": round(time.perf_counter() - t0, 1), "versions": versions(),
                                           "config": job.config()}, indent=1).encode())
    return rows


def make_executor(study: StudyConfig):
    """The submitit executor of `study.executor`, its logs and pickled results under `<out>/jobs`."""
    import submitit

    folder = Path(study.output_dir) / "jobs" / "%j"
    if study.executor == "debug":
        return submitit.DebugExecutor(folder=folder)
    if study.executor == "local":
        executor = submitit.LocalExecutor(folder=folder)
        executor.update_parameters(timeout_min=study.job_timeout_min)  # submitit's local default is 2 minutes
        return executor
    executor = submitit.AutoExecutor(folder=folder, cluster="slurm")
    s = study.slurm
    executor.update_parameters(timeout_min=study.job_timeout_min, cpus_per_task=s.cpus_per_task,
                               gpus_per_node=s.gpus_per_node, slurm_partition=s.partition,
                               slurm_array_parallelism=study.parallel)
    return executor


def run_rolling(executor, jobs: list[Job], parallel: int, poll_s: float = 5.0) -> None:
    """Run `jobs` through a local or debug `executor` with `parallel` in flight, the next submitted as soon as one
    finishes (a job's failure raises here, after the others in flight finish)."""
    queue, running, failed = list(jobs), [], None
    while queue or running:
        while queue and len(running) < parallel and failed is None:
            job = queue.pop(0)
            running.append((job, executor.submit(run_job, job)))
        for job, future in [(j, f) for j, f in running if f.done()]:
            running.remove((job, future))
            try:
                future.result()
                print(f"done: {job.task} / {job.arm} / seed {job.seed}", flush=True)
            except Exception as error:  # noqa: BLE001 - re-raised once the jobs in flight are done
                failed = failed or error
        if failed is not None and not running:
            raise failed
        if running:
            time.sleep(poll_s)


def run_phase(executor, study: StudyConfig, phase: str, phase_jobs: list[Job], pending: list[Job]) -> None:
    import submitit

    print(f"study: {len(phase_jobs)} {phase} jobs, {len(phase_jobs) - len(pending)} finished on disk, "
          f"{len(pending)} to run ({study.executor} executor, {study.parallel} at once)", flush=True)
    if isinstance(executor, submitit.AutoExecutor):
        for future in executor.map_array(run_job, pending) if pending else []:
            future.result()
    else:
        run_rolling(executor, pending, study.parallel)


def check_round0(shared: Job, recorded: list[Job]) -> None:
    """Refuse a shared round 0 (made here, e.g. on another machine than the records) whose labels or held-out
    success differ from the round 0 of the `recorded` arm jobs that started from it: the arms would not share one."""
    from lerobot_dagger.errors import ConfigError

    made = json.loads(Path(shared.record).read_text())["rows"][0]
    for job in recorded:
        kept = json.loads(Path(job.record).read_text())["rows"][0]
        if (kept["expert_labels"], kept["success_rate"]) != (made["expert_labels"], made["success_rate"]):
            raise ConfigError(
                f"the shared round 0 at {shared.run_dir} ({made['expert_labels']} labels, success "
                f"{made['success_rate']}) is not the round 0 of the record {job.record} ({kept['expert_labels']} "
                f"labels, success {kept['success_rate']}): a study's arms share one round 0, so rerun that record's "
                f"job too (delete it) or make round 0 where the records were made")


def select_jobs(jobs: list[Job], tasks=None, arms=None, seeds=None) -> list[Job]:
    """The jobs of the named tasks, arms and seeds (None: all); a name the study does not have is refused."""
    from lerobot_dagger.errors import ConfigError

    for name, wanted, have in (("--tasks", tasks, {j.task for j in jobs}), ("--arms", arms, {j.arm for j in jobs}),
                               ("--seeds", seeds, {j.seed for j in jobs})):
        unknown = sorted(set(wanted or ()) - have)
        if unknown:
            raise ConfigError(f"{name} {unknown} not in the study; expected some of {sorted(have)}")
    return [j for j in jobs if (tasks is None or j.task in tasks) and (arms is None or j.arm in arms)
            and (seeds is None or j.seed in seeds)]


def run_study(study: StudyConfig, selected: list[Job] | None = None) -> tuple[list[dict], list[Job]]:
    """Run the `selected` jobs (default: all) that have no up-to-date record, and the shared round-0 jobs they
    start from; (every up-to-date record's rows, the study's jobs without one)."""
    import cloudpickle

    # The job function travels by value: this script is not an importable module where the job runs.
    cloudpickle.register_pickle_by_value(sys.modules[run_job.__module__])
    round0_jobs, jobs = study_jobs(study)
    selected = jobs if selected is None else selected
    status = {job.record: record_status(job) for job in jobs}
    todo = [job for job in selected if status[job.record][0] != "done"]
    for job in todo:
        if status[job.record][0] == "stale":
            print(f"study: rerunning {job.task} / {job.arm} / seed {job.seed}: {status[job.record][1]}", flush=True)
    needed = [j for j in round0_jobs if j.run_dir in {job.round0_from for job in todo}]
    executor = make_executor(study)
    # Two phases: every arm job that starts from a shared round 0 needs it finished.
    run_phase(executor, study, "shared round 0", needed, [j for j in needed if not Path(j.record).exists()])
    for shared in needed:
        check_round0(shared, [job for job in jobs if job.round0_from == shared.run_dir
                              and status[job.record][0] == "done"])
    run_phase(executor, study, "arm", selected, todo)
    done = {job.record for job in jobs if record_status(job)[0] == "done"}
    records = [json.loads(Path(job.record).read_text()) for job in jobs if job.record in done]
    rows = [row | {"job_seconds": record["seconds"]} for record in records for row in record["rows"]]
    return rows, [job for job in jobs if job.record not in done]


def write_csv(rows: list[dict], path: Path) -> Path:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return path


def read_csv(path: Path) -> list[dict]:
    """The rows of `write_csv`, with its numbers as numbers."""
    ints = {"seed", "round", "expert_labels", "expert_steps", "context_switches", "interventions", "n_eval_episodes"}
    floats = {"expert_cost", "success_rate", "success_ci_low", "success_ci_high", "job_seconds"}
    with path.open() as f:
        return [{k: int(v) if k in ints else float(v) if k in floats else v for k, v in row.items()}
                for row in csv.DictReader(f)]


def _grouped(rows: list[dict], by: str) -> dict[tuple[str, str], dict[int, list[dict]]]:
    """(task, arm) → each value of the column `by` (round, seed) → its rows, in the rows' order (a job's rows come in
    round order)."""
    out: dict[tuple[str, str], dict[int, list[dict]]] = {}
    for r in rows:
        out.setdefault((r["task"], r["arm"]), {}).setdefault(r[by], []).append(r)
    return out


def plot_study(rows: list[dict], out: Path) -> list[Path]:
    """One PNG per task: success against each of `AXES`, a line per arm (mean over its seeds, band lowest-highest),
    each arm its own colour and marker, the legend naming its seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    grouped, written = _grouped(rows, "round"), []
    seeds_of = {key: sorted(by_seed) for key, by_seed in _grouped(rows, "seed").items()}
    for task in dict.fromkeys(r["task"] for r in rows):
        arms = [arm for t, arm in grouped if t == task]
        colours = plt.get_cmap("tab20" if len(arms) > 10 else "tab10")
        fig, axes = plt.subplots(1, len(AXES), figsize=(5 * len(AXES) + 2.5, 4), squeeze=False)
        for ax, (column, label) in zip(axes[0], AXES.items()):
            for i, arm in enumerate(arms):
                rounds = grouped[(task, arm)]
                x = [np.mean([r[column] for r in rounds[k]]) for k in sorted(rounds)]
                y = [[100 * r["success_rate"] for r in rounds[k]] for k in sorted(rounds)]
                seeds = ", ".join(map(str, seeds_of[(task, arm)]))
                colour = colours(i % colours.N)
                ax.plot(x, [np.mean(v) for v in y], marker="os^vDP*X"[i % 8], color=colour,
                        label=f"{arm} (seeds {seeds})")
                ax.fill_between(x, [min(v) for v in y], [max(v) for v in y], color=colour, alpha=0.12)
            ax.set_xlabel(label)
            ax.set_ylabel("success on held-out seeds (%)")
            ax.set_ylim(0, 100)
            ax.grid(alpha=0.3)
        axes[0][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
        fig.suptitle(f"{task}: mean over each arm's seeds, band from its lowest to its highest seed")
        fig.tight_layout()
        path = out / f"study_{task}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def study_table(rows: list[dict], expected: list[tuple[str, str, int]] | None = None) -> str:
    """The Markdown table of the rows, a line per task and arm: the mean success over seeds of each round, and at
    the last round the means of the cumulative counts and each seed's success; then the jobs' wall times and, of
    the `expected` (task, arm, seed) jobs, those without rows."""
    lines = ["| task | arm | seeds | success by round, mean over seeds (%) | expert labels | expert cost | "
             "context switches | last round per seed (%) |", "|---|---|---|---|---|---|---|---|"]
    for (task, arm), rounds in _grouped(rows, "round").items():
        by_round = " → ".join(f"{100 * sum(r['success_rate'] for r in rounds[k]) / len(rounds[k]):.1f}"
                              for k in sorted(rounds))
        last = sorted(rounds[max(rounds)], key=lambda r: r["seed"])
        mean = {c: sum(r[c] for r in last) / len(last) for c in ("expert_labels", "expert_cost", "context_switches")}
        per_seed = " / ".join(f"{100 * r['success_rate']:.1f}" for r in last)
        lines.append(f"| {task} | {arm} | {', '.join(str(r['seed']) for r in last)} | {by_round} | "
                     f"{mean['expert_labels']:.0f} | {mean['expert_cost']:.0f} | {mean['context_switches']:.0f} | "
                     f"{per_seed} |")
    episodes = sorted({r["n_eval_episodes"] for r in rows})
    jobs = {(r["task"], r["arm"], r["seed"]): r["job_seconds"] for r in rows}
    notes = [f"Success on {', '.join(map(str, episodes))} held-out seeds per checkpoint, seeds in increasing order."]
    if jobs:
        walls = sorted(jobs.values())
        notes.append(f"{len(jobs)} jobs, {sum(walls) / 3600:.1f} h of job wall time in all, one job "
                     f"{walls[0] / 60:.0f}-{walls[-1] / 60:.0f} min (median {walls[len(walls) // 2] / 60:.0f}).")
    missing = [job for job in expected or () if job not in jobs]
    if missing:
        notes.append(f"Partial: {len(missing)} of the study's {len(expected)} jobs have no results yet: "
                     + missing_jobs(missing, expected) + ".")
    return "\n".join(lines) + "\n\n" + "\n".join(notes) + "\n"


#: The study's questions (issues "The evidence", "Gated DAgger variants", "Label-budget variants"), per task: points
#: over BC at equal labels, final success (%), and whether Warm-Stagger is asked to beat BC at equal cost there.
GOALS = {"transfer_cube": {"over_bc": 15, "final": 95}, "insertion": {"over_bc": 25, "final": 85, "stagger_cost": True}}
#: Fractions of the labels asked for: of BC's to reach its last-round success; of HG-DAgger's new ones (after round
#: 0) for a gated arm to reach HG-DAgger's last-round success; of β-DAgger's new ones for `lazy_dagger_query`, at 95%
#: of its success. Fewer context switches of LazyDAgger than SafeDAgger.
LABELS_OF_BC, LABELS_OF_HG, LABELS_OF_DAGGER, SHARE_OF_DAGGER, FEWER_SWITCHES = 1 / 3, 0.40, 1 / 3, 0.95, 0.40
GATED = ("ensemble_dagger", "safe_dagger", "lazy_dagger", "thrifty_dagger")


def _over(curve: dict[int, list[dict]], other: dict[int, list[dict]], column: str) -> float:
    """Points of `curve`'s success over `other`'s at the same `column` value (labels or cost): at the smaller of
    their last-round values, each interpolated linearly between its checkpoints; the mean over the seeds both
    have."""
    import numpy as np

    def at(rows: list[dict], x: float) -> float:
        return float(np.interp(x, [r[column] for r in rows], [r["success_rate"] for r in rows]))

    gaps = []
    for s in sorted(set(curve) & set(other)):
        x = min(curve[s][-1][column], other[s][-1][column])
        gaps.append(100 * (at(curve[s], x) - at(other[s], x)))
    return sum(gaps) / len(gaps)


def _to_reach(curve: dict[int, list[dict]], other: dict[int, list[dict]], share: float = 1.0,
              new: bool = False) -> list[float | None]:
    """Per seed both have, the labels at which `curve` first reaches `share` of `other`'s last-round success, as a
    fraction of `other`'s last-round labels (`new`: both counted after round 0); None where it never does."""
    out = []
    for s in sorted(set(curve) & set(other)):
        since = other[s][0]["expert_labels"] if new else 0
        target = share * other[s][-1]["success_rate"] - 1e-9
        labels = next((r["expert_labels"] for r in curve[s][int(new):] if r["success_rate"] >= target), None)
        out.append(None if labels is None else (labels - since) / (other[s][-1]["expert_labels"] - since))
    return out


def _ratio(values: list[float | None]) -> str:
    """The mean of the seeds' fractions, and on how many seeds the target was not reached."""
    reached = [v for v in values if v is not None]
    if not reached:
        return "not reached" if values else "–"
    mean = f"{sum(reached) / len(reached):.2f}×"
    missed = len(values) - len(reached)
    return f"{mean} (not reached on {missed} of {len(values)})" if missed else mean


def _mean(values: list[float | None]) -> float | None:
    return sum(values) / len(values) if values and None not in values else None


def study_goals(rows: list[dict], expected: list[tuple[str, str, int]] | None = None) -> str:
    """The study's questions answered from its rows, per task: a table of each arm against BC (its success against
    BC's at equal labels, `_over`, the same seeds; the labels at which it first reaches BC's
    last-round success, × BC's) and, for a gated arm, HG-DAgger (the new labels at which it first reaches
    HG-DAgger's last-round success, × HG-DAgger's new labels); then each goal with its verdict. A goal is judged
    only when every `expected` seed of the arms it compares is in; before that it says "not judged yet" beside the
    numbers so far. Arms are recognised by their strategy (`bc`, `hg_dagger`, `dagger`, the gated ones,
    `lazy_dagger_query` and its `selection=random` control, `stagger`)."""
    import numpy as np

    from lerobot_dagger.strategies import strategy_from_spec

    curves, lines = _grouped(rows, "seed"), []
    expected = expected or [(t, a, s) for (t, a), c in curves.items() for s in c]
    for task in dict.fromkeys(r["task"] for r in rows):
        arms = {arm: c for (t, arm), c in curves.items() if t == task}
        strategy = {arm: strategy_from_spec(next(iter(c.values()))[0]["strategy"]) for arm, c in arms.items()}
        kind = {arm: cfg.type for arm, cfg in strategy.items()}
        first = {k: next((a for a in arms if kind[a] == k), None) for k in ("bc", "hg_dagger", "dagger")}
        if first["bc"] is None:
            continue
        bc, hg = arms[first["bc"]], arms.get(first["hg_dagger"])
        complete = {a for a in arms if all(s in arms[a] for t, x, s in expected if (t, x) == (task, a))}
        lines += [f"**{task}**, against `{first['bc']}` (and, for the gated arms, `{first['hg_dagger']}`) on the seeds "
                  "both have:", "",
                  "| arm | seeds | success − BC's at its labels (points) | labels to BC's last success (× BC's) | "
                  "new labels to HG-DAgger's last success (× its) | context switches | last success (%) |",
                  "|---|---|---|---|---|---|---|"]
        summary = {}
        for arm, curve in arms.items():
            seeds = sorted(set(curve) & set(bc))
            if not seeds or arm == first["bc"]:
                continue
            gated = hg is not None and kind[arm] in GATED
            summary[arm] = {"gap": _over(curve, bc, "expert_labels"), "to_bc": _to_reach(curve, bc),
                            "to_hg": _to_reach(curve, hg, new=True) if gated else [],
                            "switches": np.mean([curve[s][-1]["context_switches"] for s in seeds]),
                            "final": np.mean([100 * curve[s][-1]["success_rate"] for s in seeds])}
            v = summary[arm]
            lines.append(f"| {arm} | {', '.join(map(str, seeds))} | {v['gap']:+.1f} | {_ratio(v['to_bc'])} | "
                         f"{_ratio(v['to_hg'])} | {v['switches']:.0f} | {v['final']:.1f} |")
        lines += ["", *_verdicts(task, arms, strategy, first, summary, complete), ""]
    return "\n".join(lines)


def _verdicts(task: str, arms: dict, strategy: dict, first: dict[str, str | None], summary: dict[str, dict],
              complete: set[str]) -> list[str]:
    """One line per goal of `task` that its arms (`strategy`: each one's parsed strategy config) can answer: the best
    arm's number, the target, met / not met / not judged yet."""
    import dataclasses

    goal, bc = GOALS.get(task, {}), first["bc"]
    kind = {arm: cfg.type for arm, cfg in strategy.items()}

    def verdict(ok: bool, compared: list[str]) -> str:
        if not all(a in complete for a in [*compared, bc]):
            return "not judged yet (seeds missing)"
        return "met" if ok else "not met"

    out = []
    gaps = {a: v["gap"] for a, v in summary.items()}
    if gaps and "over_bc" in goal:
        best = max(gaps, key=gaps.get)
        out.append(f"- At equal labels the best arm, `{best}`, is {gaps[best]:+.1f} points from BC (goal ≥ "
                   f"+{goal['over_bc']}): {verdict(gaps[best] >= goal['over_bc'], list(summary))}.")
    for column, of, target, text in (("to_bc", "BC's labels", LABELS_OF_BC, "BC's last-round success"),
                                     ("to_hg", "HG-DAgger's new labels", LABELS_OF_HG,
                                      "HG-DAgger's last-round success (gated arms)")):
        candidates = [a for a, v in summary.items() if v[column]]
        if not candidates:
            continue
        means = {a: m for a in candidates if (m := _mean(summary[a][column])) is not None}
        best = min(means, key=means.get) if means else None
        found = f"`{best}` with {means[best]:.2f}× {of}" if best else "no arm on every seed"
        compared = candidates + ([first["hg_dagger"]] if column == "to_hg" else [])
        out.append(f"- {text} is reached by {found} (goal ≤ {target:.2f}×): "
                   f"{verdict(bool(best) and means[best] <= target, compared)}.")
    for lazy in (a for a in summary if kind[a] == "lazy_dagger"):
        for safe in (a for a in summary if kind[a] == "safe_dagger" and summary[a]["switches"] > 0):
            fewer = 1 - summary[lazy]["switches"] / summary[safe]["switches"]
            out.append(f"- `{lazy}` switches control {fewer:.0%} less often than `{safe}` (goal ≥ "
                       f"{FEWER_SWITCHES:.0%}): {verdict(fewer >= FEWER_SWITCHES, [lazy, safe])}.")
    random = {a for a in arms if kind[a] == "lazy_dagger_query" and strategy[a].selection == "random"}
    for query in (a for a in summary if kind[a] == "lazy_dagger_query" and a not in random):
        if first["dagger"] is not None:
            dagger = arms[first["dagger"]]
            share = _mean(_to_reach(arms[query], dagger, SHARE_OF_DAGGER, new=True))
            found = "on no seed" if share is None else f"with {share:.2f}× its new labels"
            out.append(f"- `{query}` reaches {SHARE_OF_DAGGER:.0%} of `{first['dagger']}`'s last-round success {found} "
                       f"(goal ≤ {LABELS_OF_DAGGER:.2f}×): "
                       f"{verdict(share is not None and share <= LABELS_OF_DAGGER, [query, first['dagger']])}.")
        same = dataclasses.replace(strategy[query], selection="random")
        for control in (a for a in random if strategy[a] == same):
            over = _over(arms[query], arms[control], "expert_labels")
            out.append(f"- `{query}` against its random control `{control}` at equal labels: {over:+.1f} points "
                       f"(goal > 0): {verdict(over > 0, [query, control])}.")
    for stagger in (a for a in summary if kind[a] in ("stagger", "warm_stagger") and goal.get("stagger_cost")):
        over = _over(arms[stagger], arms[bc], "expert_cost")
        out.append(f"- Warm-Stagger (`{stagger}`) against BC at equal expert cost: {over:+.1f} points (goal > 0): "
                   f"{verdict(over > 0, [stagger])}.")
    if summary and "final" in goal:
        best = max(summary, key=lambda a: summary[a]["final"])
        out.append(f"- The best last-round success is `{best}`'s {summary[best]['final']:.1f}% (goal ≥ "
                   f"{goal['final']}%): {verdict(summary[best]['final'] >= goal['final'], list(summary))}.")
    return out


def study_report(rows: list[dict], expected: list[tuple[str, str, int]] | None = None) -> str:
    """What `study.md` and the README's block hold: the table, then the goals."""
    return study_table(rows, expected) + "\n" + study_goals(rows, expected)


def missing_jobs(missing: list[tuple[str, str, int]], expected: list[tuple[str, str, int]]) -> str:
    """`missing` (task, arm, seed) jobs in a phrase, arms grouped by the seeds they lack ("every arm" where all
    of the task's arms lack them)."""
    seeds: dict[tuple[str, str], list[int]] = {}
    for task, arm, seed in missing:
        seeds.setdefault((task, arm), []).append(seed)
    groups: dict[tuple[str, tuple[int, ...]], list[str]] = {}
    for (task, arm), s in seeds.items():
        groups.setdefault((task, tuple(sorted(s))), []).append(arm)
    arms = {task: {a for t, a, _ in expected if t == task} for task, _, _ in expected}
    return "; ".join(f"{task} seed{'s' if len(s) > 1 else ''} {', '.join(map(str, s))} of "
                     f"{'every arm' if set(group) == arms[task] and len(group) > 1 else ', '.join(group)}"
                     for (task, s), group in groups.items())


def update_readme(readme: Path, table: str) -> None:
    """Replace the text between the study-table markers of `readme` with `table`."""
    text = readme.read_text()
    if TABLE_START not in text or TABLE_END not in text:
        raise ValueError(f"{readme} has no {TABLE_START} ... {TABLE_END} block for the study's table")
    head, rest = text.split(TABLE_START, 1)
    readme.write_text(f"{head}{TABLE_START}\n{table}{TABLE_END}{rest.split(TABLE_END, 1)[1]}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, required=True, help="the study config (YAML)")
    ap.add_argument("--readme", type=Path, default=None, help="write the table into this file's study-table block")
    ap.add_argument("--tasks", nargs="+", default=None, help="run only these tasks' jobs (outputs: every record)")
    ap.add_argument("--arms", nargs="+", default=None, help="run only these arms' jobs")
    ap.add_argument("--seeds", nargs="+", type=int, default=None, help="run only these seeds' jobs")
    ap.add_argument("--report-only", action="store_true", help="run nothing: the outputs from the records there are")
    args = ap.parse_args(argv)
    study = load_study(args.config)
    study.validate()
    selected = [] if args.report_only else select_jobs(study_jobs(study)[1], args.tasks, args.arms, args.seeds)
    out = results_dir(study)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows, missing = run_study(study, selected)
    csv_path = write_csv(rows, out / "study.csv")
    rows = read_csv(csv_path)  # plots and table from the file's rows, exactly
    pngs = plot_study(rows, out)
    table = study_report(rows, expected=[(t, a, s) for t in study.tasks for a in (arm.name for arm in study.arms)
                                         for s in study.seeds])
    (out / "study.md").write_text(table)
    if args.readme:
        update_readme(args.readme, table)
    print(table)
    print(f"study: {csv_path}, {', '.join(map(str, pngs))}, {out / 'study.md'} ({time.perf_counter() - t0:.0f} s; "
          f"{len(missing)} jobs without results)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
