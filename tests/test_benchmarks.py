"""Benchmark scripts at tiny size: they run end to end on real physics, datasets and trainer, and write what they
claim (rows, plot)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
from fixtures import data_frames, insertion_expert, tiny_gated_strategy, tiny_run_config

from lerobot_dagger.config import SceneSettings, TrainSettings
from lerobot_dagger.envs import make_env, make_expert
from lerobot_dagger.envs.aloha.tasks import objects_within_reach
from lerobot_dagger.loop import run, save_config
from lerobot_dagger.policies.residual.base_checkpoint import file_hashes
from lerobot_dagger.provenance import read_episode_table

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses of the script resolve their annotations through it
    spec.loader.exec_module(module)
    return module


def test_bc_scaling_nested_demos_rows_and_plot(tmp_path, capsys):
    bc_scaling = _script("bc_scaling")
    assert bc_scaling.demo_rounds([5, 10, 20, 50]) == [(0, 5), (1, 5), (2, 10), (3, 30)]
    preset = tmp_path / "tiny.json"
    save_config(tiny_run_config(None, scene=SceneSettings(episode_length=12),
                                train=TrainSettings(steps=2, batch_size=4, log_freq=1)), preset)
    out = tmp_path / "out"
    args = ["--configs", str(preset), "--demos", "1", "2", "--seeds", "3", "--eval-episodes", "2", "--out", str(out)]
    with pytest.raises(SystemExit):  # --train names an N outside --demos: refused before anything is recorded
        bc_scaling.main([*args, "--train", "3"])
    assert not out.exists()
    assert bc_scaling.main([*args, "--train", "2"]) == 0  # one process's share: the larger set only
    # Another process that holds a training (its folder half-written) keeps it: this one skips it, deletes nothing.
    held = out / "tiny" / "seed3" / "train_001"
    (held / "theirs").mkdir(parents=True)
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from lerobot_dagger.dataset_lock import "
                               "DatasetLock; DatasetLock(sys.argv[1]).acquire(); print('held', flush=True); "
                               "time.sleep(120)", str(held)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert bc_scaling.main(args) == 0
    finally:
        holder.kill()
        holder.wait()
    assert (held / "theirs").exists() and len((out / "bc_scaling.jsonl").read_text().splitlines()) == 1
    assert "skipped tiny seed 3 demos 1" in capsys.readouterr().out
    assert bc_scaling.main(args) == 0  # the rest (the 2-demo row is reused; the killed holder's folder retrained)
    rows = [json.loads(line) for line in (out / "bc_scaling.jsonl").read_text().splitlines()]
    assert [(r["seed"], r["demos"]) for r in rows] == [(3, 2), (3, 1)]
    rows.sort(key=lambda r: r["demos"])
    assert rows[0]["demo_frames"] < rows[1]["demo_frames"]  # trained on the nested 1- and 2-demo sets
    assert all(r["n_eval_episodes"] == 2 and r["train_steps"] == 2 for r in rows)
    table = read_episode_table(out / "tiny" / "seed3" / "demos")
    assert table["dagger_round"].tolist() == [0, 1] and table["seed"].tolist() == [300000, 301000]
    assert (out / "bc_scaling.png").stat().st_size > 0
    # A second call reuses every row (nothing is retrained) and prints the same table.
    assert bc_scaling.main(args) == 0
    assert len((out / "bc_scaling.jsonl").read_text().splitlines()) == 2
    assert "seed" in capsys.readouterr().out


def test_residual_benchmark_arms_share_the_data_rows_and_plot(tmp_path, capsys):
    residual = _script("residual")
    preset = tmp_path / "tiny.json"
    save_config(tiny_run_config(None, scene=SceneSettings(episode_length=10), eval_episodes=1), preset)
    out = tmp_path / "out"
    args = ["--config_path", str(preset), "--demos", "1", "--episodes", "1", "--eval-episodes", "2",
            "--overhead-calls", "3", "--out", str(out)]
    assert residual.main(args) == 0
    rows = [json.loads(line) for line in (out / "residual_2.jsonl").read_text().splitlines()]
    assert [r["policy"] for r in rows] == ["base", "base, re-planning every 5", "finetune", "retrain", "residual"]
    assert all(r["n_eval_episodes"] == 2 for r in rows)
    tables = {arm: read_episode_table(out / arm / "dataset") for arm in residual.ARMS}
    for table in tables.values():  # round 1 collected once, by the finetune run's base, and reused by the others
        assert table[["dagger_round", "seed"]].equals(tables["finetune"][["dagger_round", "seed"]])
        assert all("/finetune/" in p for p in table.loc[table.dagger_round == 1, "checkpoint_path"])
    config = json.loads((Path(rows[-1]["checkpoint"]) / "config.json").read_text())
    assert config["type"] == "act_residual"
    assert config["base_files"] == file_hashes(rows[0]["checkpoint"])  # the head sits on the shared round-0 base
    assert json.loads((out / "overhead.json").read_text())["residual_chunk_ms"] > 0
    assert (out / "residual_2.png").stat().st_size > 0
    assert "overhead" in capsys.readouterr().out

    headroom = _script("residual_headroom")
    assert headroom.main(["--run", str(out / "finetune"), "--eval-episodes", "2", "--out", str(tmp_path / "h")]) == 0
    oracle = [json.loads(line) for line in (tmp_path / "h" / "residual_headroom_2.jsonl").read_text().splitlines()]
    assert [r["variant"] for r in oracle] == list(headroom.VARIANTS)
    assert all(r["n_eval_episodes"] == 2 and r["base"] == rows[0]["checkpoint"] for r in oracle)
    replan = json.loads((out / "finetune" / "base_replan" / "config.json").read_text())
    assert replan["n_action_steps"] == oracle[0]["horizon"]  # the composite's schedule, on a copy of the base
    assert (tmp_path / "h" / "residual_headroom_2.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="is not a loop run with a finished round 0"):
        headroom.main(["--run", str(tmp_path / "nothing"), "--out", str(tmp_path / "h2")])
    with pytest.raises(SystemExit, match="--eval-episodes=0 is invalid"):
        headroom.main(["--run", str(out / "finetune"), "--eval-episodes", "0", "--out", str(tmp_path / "h2")])
    assert not (tmp_path / "h2").exists()  # refused before anything is written


def test_residual_headroom_corrections_are_the_clipped_capped_halved_and_masked_expert_delta():
    headroom = _script("residual_headroom")
    bound = np.r_[np.full(6, 0.05), 0.2, np.full(6, 0.05), 0.2]
    label, action = np.linspace(-1, 1, 14), np.zeros(14)
    np.testing.assert_allclose(headroom.correction("push", label, action, bound, 0.4), np.clip(label, -bound, bound))
    capped = headroom.correction("capped", label, action, bound, 0.4)
    assert np.all(np.abs(capped) < 0.4) and np.all(np.sign(capped) == np.sign(label))
    np.testing.assert_allclose(capped[6], 0.4 * np.tanh(label[6] / 0.4))
    np.testing.assert_allclose(headroom.correction("half", label, action, bound, 0.4), capped / 2)
    arms = headroom.correction("capped", label, action, bound, 0.4, "arms")
    grippers = headroom.correction("capped", label, action, bound, 0.4, "grippers")
    assert np.all(arms[[6, 13]] == 0) and np.all(grippers[[0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]] == 0)
    np.testing.assert_allclose(arms + grippers, capped)


def test_query_locations_names_each_query_s_source_rollout_and_frame(tmp_path, capsys):
    from lerobot_dagger.strategies import StaggerConfig

    out = tmp_path / "stagger"
    run(tiny_run_config(out, strategy=StaggerConfig(), eval_episodes=1))
    table = read_episode_table(out / "dataset")
    sources = [json.loads(e)["query_of"] for e in table.extra if e and "query_of" in json.loads(e)]
    summary = _script("query_locations").query_locations(out)
    assert summary["queries"] == len(sources) == 2  # one per rollout
    failed = [not table.set_index("episode_index").success[s["episode_index"]] for s in sources]
    assert summary["from_failed_rollouts"] == np.mean(failed)
    assert summary["median_frame"] == np.median([s["frame_index"] for s in sources])
    assert summary["frames_lt_100"] == 1.0  # 20-step rollouts
    assert _script("query_locations").main([str(out)]) == 0 and str(out) in capsys.readouterr().out
    with pytest.raises(SystemExit, match="expected a `lerobot-dagger run` folder"):
        _script("query_locations").query_locations(tmp_path)


def test_expert_quality_counts_an_object_thrown_out_of_reach_as_unrecoverable():
    """Early noise on insertion seed 17 flings the socket: at hand-over it is above the table and within reach,
    flying at ~0.9 m/s towards the left edge, where it comes to rest out of reach whatever the arms do. The benchmark
    decides that from a copy of the physics and leaves the episode's own state untouched. The perturbing
    policy's expert is the plain one (without options, as the benchmark's; here the one before its waist push, with
    which this state was found)."""
    quality = _script("expert_quality")
    env = make_env("insertion")
    perturber, expert = insertion_expert(waist_push=False), make_expert("insertion", grasp_hysteresis=True)
    env.reset(seed=17)
    assert quality.perturb(env, perturber, 17, "early_noise") == ("thrown", 87)
    u = env.unwrapped
    assert objects_within_reach(u.data.qpos[16:]) and u.get_state().step == 87  # in reach at hand-over
    for _ in range(150):  # with the expert acting, it comes to rest out of reach (x -0.34) within 3 s
        env.step(expert.act(u.get_state()))
    assert not objects_within_reach(u.data.qpos[16:])
    env.reset(seed=68)  # a socket knocked aside but at rest: recoverable
    assert quality.perturb(env, perturber, 68, "early_noise") == ("ok", 74)
    env.close()


def test_expert_quality_lets_a_tumbling_object_come_to_rest_before_judging_its_reach():
    """Insertion seed 168's early noise, from the expert before its far-reach HOME rule and its waist push, leaves the
    socket tumbling along the table at 0.27 m/s: a second later it is still on the table and moving, two seconds later
    off its front edge. The benchmark runs the copy of the physics on until it rests, so the state counts as thrown."""
    quality = _script("expert_quality")
    env = make_env("insertion")
    env.reset(seed=168)
    straight = insertion_expert(far_reach=False, waist_push=False)
    assert quality.perturb(env, straight, 168, "early_noise") == ("thrown", 69)
    u = env.unwrapped
    assert objects_within_reach(u.data.qpos[16:])
    data = mujoco.MjData(u.model)
    mujoco.mj_copyData(data, u.model, u.data)
    mujoco.mj_step(u.model, data, 50 * u.n_substeps)
    assert objects_within_reach(data.qpos[16:]) and np.linalg.norm(data.qvel[22:25]) > quality.FLIGHT_SPEED
    env.close()


def _tiny_study(tmp_path: Path, **fields) -> Path:
    preset = tmp_path / "tiny.json"
    save_config(tiny_run_config(None, scene=SceneSettings(episode_length=12), eval_episodes=1,
                                train=TrainSettings(steps=2, round_steps=2, batch_size=4, log_freq=1)), preset)
    study = {"output_dir": str(tmp_path / "study"), "tasks": {"transfer_cube": str(preset)},
             "arms": [{"name": "bc", "strategy": "bc"},
                      {"name": "hg", "strategy": "hg_dagger:threshold=0.2,min_takeover_steps=2"}],
             "seeds": [4], "reeval_episodes": 2, "parallel": 1, "executor": "local"} | fields
    path = tmp_path / "study.json"
    path.write_text(json.dumps(study))
    return path


def test_study_config_refuses_unknown_tasks_strategies_and_mismatched_presets(tmp_path, monkeypatch):
    from lerobot_dagger.errors import ConfigError

    study = _script("study")
    monkeypatch.chdir(BENCHMARKS.parent)  # the shipped study names its presets from the repository's root
    shipped = study.load_study(Path("configs/study.yaml"))
    shipped.validate()
    round0, jobs = study.study_jobs(shipped)
    assert len(jobs) == 2 * 14 * 3 and len(round0) == 2 * 3  # every shipped arm (the residual's too) shares round 0
    assert {j.round0_from for j in jobs} == {j.run_dir for j in round0}
    good = json.loads(_tiny_study(tmp_path).read_text())
    own = dict(good, arms=[*good["arms"], {"name": "wide", "strategy": "bc", "overrides": ["--policy.dim_model=48"]}])
    path = tmp_path / "own.json"
    path.write_text(json.dumps(own))
    round0, jobs = study.study_jobs(study.load_study(path))
    assert [j.round0_from is None for j in jobs] == [False, False, True]  # a wider policy makes its own round 0
    cases = [({"tasks": {"stacking": good["tasks"]["transfer_cube"]}}, "Unknown task 'stacking' in study.tasks"),
             ({"tasks": {"insertion": good["tasks"]["transfer_cube"]}},
              "is a 'transfer_cube' preset; expected 'insertion'"),
             ({"arms": [{"name": "x", "strategy": "dagger2"}]}, "Unknown strategy 'dagger2'"),
             ({"arms": [{"name": "x", "strategy": "bc"}, {"name": "x", "strategy": "hg_dagger"}]}, "expected unique"),
             ({"arms": [{"name": "round0", "strategy": "bc"}]}, "other than 'round0'"),
             ({"seeds": [1, 1]}, r"study.seeds=\[1, 1\] is invalid"),
             ({"executor": "ray"}, "study.executor='ray' is invalid")]
    for i, (bad, message) in enumerate(cases):
        path = tmp_path / f"bad{i}.json"
        path.write_text(json.dumps(good | bad))
        with pytest.raises(ConfigError, match=message):
            study.load_study(path).validate()
        assert not (tmp_path / "study").exists()  # refused before anything is written


def test_study_refuses_a_shared_round0_unlike_the_one_its_records_started_from(tmp_path):
    """A round 0 made again (on another machine, with other library versions) must be the records' round 0: same
    labels and held-out success, else the arms run from it would not share one with the recorded arms."""
    from lerobot_dagger.errors import ConfigError

    study = _script("study")
    _, jobs = study.study_jobs(study.load_study(_tiny_study(tmp_path)))
    shared = tmp_path / "round0.json"
    row = {"round": 0, "expert_labels": 120, "success_rate": 0.5}
    shared.write_text(json.dumps({"rows": [row]}))
    recorded = Path(jobs[0].record)
    recorded.parent.mkdir(parents=True)
    recorded.write_text(json.dumps({"rows": [row, row | {"round": 1, "expert_labels": 150}]}))
    round0 = dataclasses.replace(jobs[0], arm="round0", record=str(shared))
    study.check_round0(round0, [jobs[0]])  # the same round 0: accepted
    shared.write_text(json.dumps({"rows": [row | {"success_rate": 0.55}]}))
    with pytest.raises(ConfigError, match=r"\(120 labels, success 0.55\) is not the round 0 of the record .*seed4.json "
                                          r"\(120 labels, success 0.5\)"):
        study.check_round0(round0, [jobs[0]])


def test_study_runs_through_submitit_is_killed_and_resumes_without_rerunning_finished_jobs(tmp_path):
    """The local executor runs each job as a process; a study killed after its first job continues with the
    second only, and its CSV, plot and table come from the same rows. Both studies run as processes of their own,
    as a user runs them: importing submitit configures `logging` process-wide (`dictConfig`, its handlers bound to
    the streams of that moment), which inside a pytest worker broke the capture of the tests after it."""
    import os
    import signal
    import subprocess
    import time

    from lerobot_dagger.errors import ConfigError

    config = _tiny_study(tmp_path)
    command = [sys.executable, str(BENCHMARKS / "study.py"), "--config", str(config)]
    proc = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = tmp_path / "study/results/transfer_cube/bc/seed4.json"
    deadline = time.monotonic() + 240
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.5)
    assert first.exists(), f"the first job did not finish (study exit code {proc.poll()})"
    os.killpg(proc.pid, signal.SIGKILL)  # the study and the job process it runs now
    proc.wait()
    finished = first.stat().st_mtime_ns

    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- study-table:start -->\nold\n<!-- study-table:end -->\nrest\n")
    resumed = subprocess.run([*command, "--readme", str(readme)], capture_output=True, text=True, timeout=400)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "1 finished on disk, 1 to run" in resumed.stdout
    assert first.stat().st_mtime_ns == finished  # not run again
    study = _script("study")
    rows = study.read_csv(tmp_path / "study/results/study.csv")
    assert [(r["arm"], r["round"]) for r in rows] == [("bc", 0), ("bc", 1), ("hg", 0), ("hg", 1)]
    assert all(r["seed"] == 4 and r["n_eval_episodes"] == 2 for r in rows)
    assert rows[1]["expert_labels"] > rows[0]["expert_labels"] == rows[2]["expert_labels"]  # round 0: the same demos
    shared = tmp_path / "study/runs/transfer_cube/round0/seed4"
    assert rows[0]["success_rate"] == rows[2]["success_rate"] == json.loads(
        (shared / "job.json").read_text())["rows"][0]["success_rate"]  # one round 0, re-evaluated once, copied
    assert json.loads((tmp_path / "study/runs/transfer_cube/hg/seed4/config.json").read_text())["round0_from"] == str(
        shared)
    table = (tmp_path / "study/results/study.md").read_text()
    assert table == study.study_report(rows) and table in readme.read_text() and "old" not in readme.read_text()
    assert "**transfer_cube**" in table and "| hg | 4 |" in table  # the goals, from the same rows
    assert readme.read_text().startswith("intro\n") and readme.read_text().endswith("rest\n")
    assert (tmp_path / "study/results/study_transfer_cube.png").stat().st_size > 0
    assert all(r["job_seconds"] > 0 for r in rows) and "Partial" not in table

    # Another machine with the records alone (no runs): nothing runs, not even the shared round 0; the same rows.
    elsewhere = dict(json.loads(config.read_text()), output_dir=str(tmp_path / "elsewhere"),
                     results_dir=str(tmp_path / "study/results"))
    config.write_text(json.dumps(elsewhere))
    again = subprocess.run([*command, "--report-only"], capture_output=True, text=True, timeout=400)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "0 shared round 0 jobs" in again.stdout and "0 arm jobs" in again.stdout  # --report-only: nothing selected
    again = subprocess.run(command, capture_output=True, text=True, timeout=400)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "0 shared round 0 jobs" in again.stdout and "2 finished on disk, 0 to run" in again.stdout
    assert study.read_csv(tmp_path / "study/results/study.csv") == rows and not (tmp_path / "elsewhere/runs").exists()
    # A record made with another config is stale (the changed field named); the others stay done.
    changed = dict(elsewhere, arms=[elsewhere["arms"][0], {"name": "hg", "strategy": "hg_dagger:threshold=0.3,"
                                                                                        "min_takeover_steps=2"}])
    config.write_text(json.dumps(changed))
    _, jobs = study.study_jobs(study.load_study(config))
    record = json.loads(first.read_text())
    del record["config"]["run"]["cost"]  # as if written before the cost model existed: its defaults are no change
    first.write_text(json.dumps(record))
    status = [study.record_status(job) for job in jobs]
    assert status[0][0] == "done" and status[1][0] == "stale" and "strategy.threshold: 0.2 → 0.3" in status[1][1]
    # Run again where the old run is: it is set aside, the job reruns from the shared round 0, the record is renewed.
    config.write_text(json.dumps(dict(changed, output_dir=str(tmp_path / "study"))))
    rerun = subprocess.run([*command, "--arms", "hg"], capture_output=True, text=True, timeout=400)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert "rerunning transfer_cube / hg / seed 4" in rerun.stdout and "1 to run" in rerun.stdout
    assert (tmp_path / "study/runs/transfer_cube/hg/seed4.stale/config.json").exists()
    renewed = json.loads((tmp_path / "study/results/transfer_cube/hg/seed4.json").read_text())
    assert renewed["config"]["run"]["strategy"]["threshold"] == 0.3
    assert [renewed["rows"][0][k] for k in ("expert_labels", "success_rate")] == [rows[2][k] for k in (
        "expert_labels", "success_rate")]  # the same shared round 0
    with pytest.raises(ConfigError, match=r"--arms \['dagger'\] not in the study; expected some of \['bc', 'hg'\]"):
        study.select_jobs(jobs, arms=["dagger"])
    assert study.select_jobs(jobs, arms=["hg"], seeds=[4]) == [jobs[1]]
    partial = study.study_table(rows[:2], expected=[("transfer_cube", "bc", 4), ("transfer_cube", "hg", 4)])
    assert partial.endswith("Partial: 1 of the study's 2 jobs have no results yet: transfer_cube seed 4 of hg.\n")
    everything = [(t, a, s) for t in ("transfer_cube", "insertion") for a in ("bc", "hg") for s in (0, 1, 2)]
    assert study.missing_jobs([j for j in everything if j[:2] != ("transfer_cube", "bc") or j[2] != 0],
                              everything) == ("transfer_cube seeds 1, 2 of bc; transfer_cube seeds 0, 1, 2 of hg; "
                                              "insertion seeds 0, 1, 2 of every arm")


def test_execution_horizon_evaluates_one_checkpoint_under_each_horizon(tmp_path):
    """Each setting is the same weights with only `n_action_steps` / `temporal_ensemble_coeff` changed; a horizon
    longer than the chunk is refused naming it."""
    from lerobot_dagger.loop import read_progress

    horizon = _script("execution_horizon")
    base = run(tiny_run_config(tmp_path / "run", rounds=0, eval_episodes=1))
    ckpt = Path(read_progress(base)["checkpoints"]["0"])
    out = tmp_path / "horizon.jsonl"
    args = ["--checkpoint", str(ckpt), "--n_action_steps", "1", "5", "--temporal_ensemble", "0.01",
            "--episodes", "2", "--episode_length", "20", "--out", str(out)]
    assert horizon.main(args) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["n_action_steps"], r["temporal_ensemble_coeff"]) for r in rows] == [(1, None), (5, None), (1, 0.01)]
    assert all(r["n_eval_episodes"] == 2 for r in rows)
    copy = horizon.with_horizon(ckpt, tmp_path / "copy", 1, 0.01)
    a, b = json.loads((ckpt / "config.json").read_text()), json.loads((copy / "config.json").read_text())
    assert {k for k in a if a[k] != b[k]} == {"n_action_steps", "temporal_ensemble_coeff"}
    assert (copy / "model.safetensors").read_bytes() == (ckpt / "model.safetensors").read_bytes()
    with pytest.raises(ValueError, match="n_action_steps=6 is invalid; expected 1..chunk_size=5"):
        horizon.with_horizon(ckpt, tmp_path / "bad", 6, None)


def test_dagger_vs_bc_reevaluations_of_separate_processes_join(tmp_path):
    # A process re-evaluating its own strategies replaces their rows and keeps the other processes' runs.
    dagger_vs_bc = _script("dagger_vs_bc")
    path = tmp_path / "reeval_200.jsonl"
    row = lambda run, r, success: {"run": run, "round": r, "success_rate": success}  # noqa: E731
    assert dagger_vs_bc.merge_rows(path, [row("bc", 0, 0.1), row("bc", 1, 0.2)]) == []
    dagger_vs_bc.merge_rows(path, [row("hg_dagger", 0, 0.1), row("hg_dagger", 1, 0.3)])
    kept = dagger_vs_bc.merge_rows(path, [row("bc", 0, 0.1), row("bc", 1, 0.25), row("bc", 2, 0.4)])
    assert [r["run"] for r in kept] == ["hg_dagger", "hg_dagger"]
    on_disk = [json.loads(line) for line in path.read_text().splitlines()]
    assert [(r["run"], r["round"], r["success_rate"]) for r in on_disk] == [
        ("hg_dagger", 0, 0.1), ("hg_dagger", 1, 0.3), ("bc", 0, 0.1), ("bc", 1, 0.25), ("bc", 2, 0.4)]


def test_dagger_vs_bc_table_counts_context_switches_per_run(capsys):
    # Two runs of one strategy (other options) side by side: each row's switches are its own run's cumulative count.
    dagger_vs_bc = _script("dagger_vs_bc")
    common = {"strategy": "hg_dagger", "cumulative_expert_labels": 100, "success_rate": 0.5, "success_ci_low": 0.4,
              "success_ci_high": 0.6}
    rows = [common | {"run": run, "round": r, "context_switches": n}
            for run, counts in (("hg_dagger", [0, 3, 4]), ("hg_dagger-stall_window=50", [0, 5, 6])) for r, n in
            enumerate(counts)]
    dagger_vs_bc.print_rows(rows)
    lines = capsys.readouterr().out.splitlines()
    assert [(line.split()[0], int(line.split()[4])) for line in lines] == [
        ("hg_dagger", 0), ("hg_dagger", 3), ("hg_dagger", 7),
        ("hg_dagger-stall_window=50", 0), ("hg_dagger-stall_window=50", 5), ("hg_dagger-stall_window=50", 11)]


def test_generalization_gap_re_makes_the_training_demos_and_refuses_other_expert_settings(tmp_path, capsys):
    """The training episodes are re-made from their seeds and checked against the dataset's actions; the summary's
    parts are consistent (groups average to the whole, phase counts to the states); a preset whose expert differs
    from the one that recorded the dataset is refused naming the episode."""
    from lerobot_dagger.loop import read_progress

    gap = _script("generalization_gap")
    cfg = tiny_run_config(tmp_path / "run", rounds=0, eval_episodes=1)
    preset = tmp_path / "tiny.json"
    save_config(cfg, preset)
    run(cfg)
    ckpt = read_progress(tmp_path / "run")["checkpoints"]["0"]
    out = tmp_path / "gap.json"
    args = ["--config_path", str(preset), "--checkpoint", ckpt, "--dataset", str(tmp_path / "run" / "dataset"),
            "--heldout", "2", "--out", str(out)]
    assert gap.main(args) == 0
    result = json.loads(out.read_text())
    for name, episodes in (("train", cfg.initial_demos), ("heldout", 2)):
        part = result[name]
        assert part["episodes"] == episodes and part["states"] == episodes * cfg.scene.episode_length
        widths = {"left joints": 6, "left gripper": 1, "right joints": 6, "right gripper": 1}
        whole = sum(widths[g] * e for g, e in part["groups"].items()) / 14
        assert abs(whole - part["error"]) < 1e-9 and part["error"] > 0
        for arm in ("left", "right"):
            assert sum(n for n, _ in part["phases"][arm].values()) == part["states"]
    assert "heldout" in capsys.readouterr().out
    with pytest.raises(SystemExit, match=r"episode 0 \(seed 0\) re-made by the preset's expert differs"):
        gap.main([*args, "--overrides=--collection.expert.skill=0.5"])
    with pytest.raises(SystemExit):  # no checkpoint there: refused in one line before any episode runs
        gap.main([*args[:2], "--checkpoint", str(tmp_path / "none"), *args[4:]])


def test_gripper_errors_count_runs_under_the_learner_and_the_takeovers_that_follow_them():
    """Episode 0: a 3-step error run (a takeover starts 4 frames later: caught), a 2-step one cut by an expert frame
    (not an error); episode 1: a 5-step run (no takeover in its episode: not caught), which does not join episode
    0's last wrong frame."""
    gap = _script("supervision_gap")
    wrong = np.array([0, 1, 1, 1, 0, 0, 1, 1, 0, 1, 1, 1, 1, 1, 1], bool)
    learner = np.array([1, 1, 1, 1, 1, 0, 1, 1, 0, 1, 1, 1, 1, 1, 1], bool)
    onset = ~learner & np.r_[True, learner[:-1]]
    episodes = np.array([0] * 10 + [1] * 5)
    assert gap.gripper_errors(wrong, learner, onset, episodes) == (2, 1)
    assert gap.gripper_errors(wrong, learner, onset, episodes, within=3) == (2, 0)


def test_supervision_gap_reads_a_gated_round_against_its_thresholds(tmp_path, capsys):
    """Every round-1 frame is counted once, under the expert or the learner; the thresholds printed are the ones
    recorded with the round's episodes; the takeovers add up to the expert's frames; with a cross-fitted gate the
    fold policies' discrepancy on the training frames is the one the gate was fit on; a round without a previous
    checkpoint is refused naming it."""
    from lerobot_dagger.gating.bundle import GateBundle
    from lerobot_dagger.gating.frames import CrossFitSettings
    from lerobot_dagger.loop import read_progress
    from lerobot_dagger.schema import ControlSource

    gap = _script("supervision_gap")
    out = tmp_path / "run"
    strategy = tiny_gated_strategy("lazy_dagger")
    # thresholds every learner frame exceeds, so that the action groups' shares are printed
    strategy.cross_fit, strategy.tau_sup, strategy.tau_auto = CrossFitSettings(folds=2), 1e-4, 5e-5
    run(tiny_run_config(out, strategy=strategy, eval_episodes=1))
    assert gap.main(["--run", str(out), "--out", str(tmp_path / "gap.json")]) == 0
    result = json.loads((tmp_path / "gap.json").read_text())
    table = read_episode_table(out / "dataset")
    params = json.loads(table.loc[table.dagger_round == 1, "strategy_params"].iloc[0])
    assert result["thresholds"] == params["thresholds"] and set(params["thresholds"]) >= {"tau_auto", "tau_sup"}
    frames = data_frames(out / "dataset")
    round1 = frames[frames.dagger_round == 1]
    counted = sum(v["frames"] for k, v in result["sets"].items() if k.startswith("round R"))
    assert counted == len(round1)
    expert = int((round1.control_source.to_numpy().reshape(-1) == int(ControlSource.EXPERT)).sum())
    assert sum(result["takeovers"]) == expert
    assert 0 <= result["takeovers_with_closing_label"] <= len(result["takeovers"])
    assert all(0 <= v <= 1 for pair in result["reopen_label_share"].values() for v in pair if v == v)
    assert all(0 <= v["caught"] <= v["errors"] for v in result["gripper_errors"].values())
    assert result["sets"]["training frames (rounds < R, labelled)"]["frames"] == int((frames.dagger_round == 0).sum())
    fit = GateBundle.load(read_progress(out)["gates"]["0"]).metrics
    heldout = result["sets"]["training frames, held-out (2 folds)"]
    assert heldout["quantiles"][1] == pytest.approx(fit["discrepancy_heldout_median"], rel=1e-4)
    assert sum(result["wrong_learner_frames"]["shares"].values()) == pytest.approx(1.0)
    demo_actions = np.stack(frames[frames.dagger_round == 0]["action"].to_numpy())
    assert result["closed_label_share"]["right_gripper"][0] == pytest.approx(np.mean(demo_actions[:, 13] < 0.5))
    assert "thresholds in force" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        gap.main(["--run", str(out), "--round", "2"])
    with pytest.raises(SystemExit):  # not a run folder
        gap.main(["--run", str(tmp_path)])


def test_sample_spread_is_zero_for_a_deterministic_policy_and_not_for_a_diffusion_one(tmp_path, capsys):
    """ACT in eval mode gives the same action on every draw; an (untrained) diffusion policy samples its chunk from
    noise, so its draws differ."""
    pytest.importorskip("diffusers")
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_dagger.loop import read_progress
    from lerobot_dagger.training import train_policy

    sample_spread = _script("sample_spread")
    cfg = tiny_run_config(tmp_path / "run", rounds=0, eval_episodes=1)
    base = run(cfg)
    act = read_progress(base)["checkpoints"]["0"]
    diffusion = DiffusionConfig(n_obs_steps=2, horizon=8, n_action_steps=4, drop_n_last_frames=3, down_dims=(16, 32),
                                kernel_size=3, n_groups=4, diffusion_step_embed_dim=16, num_train_timesteps=10,
                                pretrained_backbone_weights=None, device="cpu", push_to_hub=False)
    noisy = train_policy(base / "dataset", repo_id="local/run", policy=diffusion, output_dir=tmp_path / "diffusion",
                         settings=TrainSettings(steps=2, batch_size=4)).checkpoint_dir
    stds, errors = sample_spread.spread(act, cfg, seed=0, every=5, samples=3)
    assert stds.shape == errors.shape == (4,) and np.all(stds < 1e-6) and np.all(errors > 0)  # float32 rounding
    stds, _ = sample_spread.spread(noisy, cfg, seed=0, every=5, samples=3)
    assert np.all(stds > 1e-3)
    preset = tmp_path / "tiny.json"
    save_config(cfg, preset)
    assert sample_spread.main([act, str(noisy), "--config_path", str(preset), "--every", "10", "--samples", "2"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if " states, " in line]
    assert "(act, prediction_type=-): 2 states, first-action std (largest dim) mean 0.0000" in lines[0]
    assert "(diffusion, prediction_type=epsilon): 2 states" in lines[1] and len(lines) == 2


def test_study_goals_compare_at_equal_labels_and_judge_only_complete_arms():
    study = _script("study")

    def curve(arm, strategy, seed, labels, success, switches=0, task="transfer_cube"):
        return [{"task": task, "arm": arm, "strategy": strategy, "seed": seed, "round": k, "expert_labels": n,
                 "expert_cost": n / 5, "success_rate": p, "context_switches": switches * k}
                for k, (n, p) in enumerate(zip(labels, success, strict=True))]

    rows = [*curve("bc", "bc", 0, [1000, 2000, 3000], [0.4, 0.6, 0.8]),
            *curve("hg", "hg_dagger", 0, [1000, 1500, 2000], [0.4, 0.7, 0.7], switches=10),
            *curve("lazy", "lazy_dagger:tau_auto=0.1", 0, [1000, 1100, 1300], [0.4, 0.7, 0.8], switches=2),
            *curve("safe", "safe_dagger", 0, [1000, 1200, 1400], [0.4, 0.5, 0.5], switches=20),
            *curve("beta", "dagger:beta=0.5", 0, [1000, 2000, 4000], [0.4, 0.5, 0.6]),
            *curve("query", "lazy_dagger_query:fraction=0.2", 0, [1000, 1500, 1900], [0.4, 0.58, 0.5]),
            *curve("query_random", "lazy_dagger_query:fraction=0.2,selection=random", 0, [1000, 1500, 2000],
                   [0.4, 0.5, 0.6])]
    report = study.study_goals(rows)
    # β-DAgger's 95% (57%) reached by `query` at its round 1: 500 of β-DAgger's 3000 new labels
    assert "`query` reaches 95% of `beta`'s last-round success with 0.17× its new labels (goal ≤ 0.33×): met" in report
    assert "against its random control `query_random` at equal labels: -8.0 points (goal > 0): not met" in report
    assert "Warm-Stagger" not in report  # asked on insertion only
    insertion = [*curve("bc", "bc", 0, [1000, 2000], [0.1, 0.3], task="insertion"),
                 *curve("warm", "stagger", 0, [1000, 1200], [0.1, 0.3], task="insertion")]
    assert "Warm-Stagger (`warm`) against BC at equal expert cost: +16.0 points (goal > 0): met" in study.study_goals(
        insertion)
    # hg at 2000 labels: 70% against BC's 60% there; lazy at 1300: 80% against BC's interpolated 46%
    assert "| hg | 0 | +10.0 | not reached | – | 20 | 70.0 |" in report
    assert "| lazy | 0 | +34.0 | 0.43× | 0.10× | 4 | 80.0 |" in report  # 1300 / 3000; (1100 - 1000) / (2000 - 1000)
    assert "| safe | 0 | +2.0 | not reached | not reached | 40 | 50.0 |" in report  # BC at 1400: 48%
    assert "| beta | 0 | -25.0 |" in report  # past BC's 3000 labels: both at 3000 (β-DAgger interpolated to 55%)
    assert "the best arm, `lazy`, is +34.0 points from BC (goal ≥ +15): met" in report
    assert "reached by `lazy` with 0.43× BC's labels (goal ≤ 0.33×): not met" in report
    assert "(gated arms) is reached by `lazy` with 0.10× HG-DAgger's new labels (goal ≤ 0.40×): met" in report
    assert "`lazy` switches control 90% less often than `safe` (goal ≥ 40%): met" in report
    assert "`lazy`'s 80.0% (goal ≥ 95%): not met" in report
    # with a seed of BC expected but missing, nothing is judged; the numbers so far stay
    partial = study.study_goals(rows, expected=[("transfer_cube", a, s) for a in ("bc", "hg", "lazy", "safe")
                                                for s in (0, 1)])
    assert "+34.0 points from BC (goal ≥ +15): not judged yet (seeds missing)" in partial and " met" not in partial


def test_a_killed_arm_job_resumes_its_run_instead_of_setting_it_aside(tmp_path, monkeypatch):
    """An arm's run starts as a copy of its shared round 0 (`round0_from` in its config.json); killed, the job's
    config is the same, so its run stays to be resumed; a run of another strategy is set aside."""
    import dataclasses

    from lerobot_dagger.loop import save_config
    from lerobot_dagger.strategies import HGDAggerConfig

    study = _script("study")
    monkeypatch.chdir(BENCHMARKS.parent)
    _, jobs = study.study_jobs(study.load_study(Path("configs/study.yaml")))
    job = dataclasses.replace(next(j for j in jobs if j.arm == "bc" and j.seed == 1), run_dir=str(tmp_path / "run"))
    assert job.round0_from is not None
    out = tmp_path / "run"
    out.mkdir()
    forked = job.run_config()
    forked.round0_from = Path(job.round0_from)  # what the loop wrote when it forked the shared round 0
    save_config(forked, out / "config.json")
    study.set_aside_other_run(out, job.run_config())
    assert (out / "config.json").exists() and not (tmp_path / "run.stale").exists()
    other = job.run_config()
    other.strategy = HGDAggerConfig()
    study.set_aside_other_run(out, other)
    assert not out.exists() and (tmp_path / "run.stale/config.json").exists()
