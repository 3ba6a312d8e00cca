"""The DAgger loop end to end at tiny size: layout, counts and labels, resume after SIGKILL, cameras, stock eval."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fixtures import (
    TINY_ACT_ARGS,
    data_frames,
    read_entities,
    tiny_act,
    tiny_diffusion,
    tiny_gated_strategy,
    tiny_run_config,
)

from lerobot_dagger import schema
from lerobot_dagger.collection import collect_round, collection_seed
from lerobot_dagger.config import CollectionSettings, EvalSettings, SceneSettings, TrainSettings
from lerobot_dagger.errors import ConfigError, DatasetMismatchError
from lerobot_dagger.evaluate import eval_seeds, evaluate
from lerobot_dagger.loop import (
    config_changes,
    encode_config,
    load_config,
    read_progress,
    run,
    save_config,
    saved_config,
)
from lerobot_dagger.provenance import read_episode_table, round_table
from lerobot_dagger.rerun_logging import LiveView
from lerobot_dagger.strategies import HGDAggerConfig


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "dagger"
    return run(tiny_run_config(out))


def test_tiny_run_layout_counts_and_labels(tiny_run):
    out = tiny_run
    table = read_episode_table(out / "dataset")
    rounds = round_table(table)
    assert rounds["dagger_round"].tolist() == [0, 1] and rounds["episodes"].tolist() == [2, 2]
    assert table.loc[table.dagger_round == 0, "strategy"].unique().tolist() == ["bc"]
    assert table.loc[table.dagger_round == 1, "strategy"].unique().tolist() == ["dagger"]
    assert table["seed"].tolist() == [
        collection_seed(0, 0, 0),
        collection_seed(0, 0, 1),
        collection_seed(0, 1, 0),
        collection_seed(0, 1, 1),
    ]
    assert set(table["seed"]).isdisjoint(eval_seeds(0, 100))

    df = data_frames(out / "dataset")
    r0, r1 = df[df.dagger_round == 0], df[df.dagger_round == 1]
    # Demos: the expert acts, every frame is a label, no learner ran.
    assert (r0.control_source == int(schema.ControlSource.EXPERT)).all() and r0.expert_labeled.all()
    assert np.isnan(np.stack(r0.policy_action)).all()
    # β-DAgger: every visited state labelled by the expert; the executed action is the expert's or the learner's.
    assert r1.expert_labeled.all() and not r1.intervention.any()
    act, expert, executed, proposal = (
        np.stack(r1[k]) for k in ("action", "expert_action", "executed_action", "policy_action")
    )
    np.testing.assert_array_equal(act, expert)
    from_expert = r1.control_source.to_numpy() == int(schema.ControlSource.BETA_EXPERT)
    np.testing.assert_array_equal(executed[from_expert], expert[from_expert])
    np.testing.assert_array_equal(executed[~from_expert], proposal[~from_expert])
    assert 0.15 < from_expert.mean() < 0.85  # β = 0.5 over 40 steps

    metrics = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["round"] for m in metrics] == [0, 1]
    assert metrics[1]["cumulative_expert_labels"] == int(table.n_expert_labels.sum()) == 80
    # The default cost model: every label here is part of a trajectory (demos, β-DAgger rollouts): C = 0.2 each.
    np.testing.assert_allclose(table.expert_cost, 0.2 * table.n_expert_labels)
    assert metrics[1]["cumulative_expert_cost"] == pytest.approx(0.2 * 80)
    assert rounds["expert_cost"].tolist() == pytest.approx([8.0, 8.0])
    for m in metrics:
        assert 0.0 <= m["success_ci_low"] <= m["success_rate"] <= m["success_ci_high"] <= 1.0
        assert m["n_eval_episodes"] == 2 and m["train_seconds"] > 0
        assert (Path(m["checkpoint"]) / "model.safetensors").is_file()
    # Round 0 trains `steps` from scratch; the warm-started round fine-tunes `round_steps`.
    assert [m["train_steps"] for m in metrics] == [4, 3]
    for m in metrics:  # the run's LR schedule reached LeRobot's trainer in every round
        train_cfg = json.loads((Path(m["checkpoint"]) / "train_config.json").read_text())
        assert (
            train_cfg["scheduler"]["type"] == "cosine_decay_with_warmup" and not train_cfg["use_policy_training_preset"]
        )
    assert (out / "success_vs_labels.png").stat().st_size > 0
    assert load_config(out / "config.json").strategy.beta == 0.5


def test_run_refuses_existing_output_without_resume(tiny_run):
    with pytest.raises(FileExistsError, match="--resume=true"):
        run(tiny_run_config(tiny_run))


def test_resume_with_a_changed_config_is_refused_before_anything_is_written(tiny_run):
    config = (tiny_run / "config.json").read_bytes()
    changed = tiny_run_config(tiny_run, scene=SceneSettings(episode_length=30), seed=1, resume=True)
    with pytest.raises(ConfigError, match=r"scene\.episode_length: 20 → 30; seed: 0 → 1.*--resume_force=true"):
        run(changed)
    assert (tiny_run / "config.json").read_bytes() == config
    old = json.loads(config)
    allowed = encode_config(tiny_run_config(tiny_run, rounds=5, eval_episodes=50, resume=True))
    assert config_changes(old, allowed) == []
    assert "strategy.type: 'dagger' → 'hg_dagger'" in config_changes(
        old, encode_config(tiny_run_config(tiny_run, strategy=HGDAggerConfig())))


def test_a_run_written_before_a_field_existed_resumes(tiny_run, tmp_path):
    """A field added to the code since the run's config.json was written takes its default there: no change."""
    old = json.loads((tiny_run / "config.json").read_text())
    del old["strategy"]["block"]  # as a run of the version before `--strategy.block` wrote it
    path = tmp_path / "config.json"
    path.write_text(json.dumps(old))
    same = encode_config(tiny_run_config(tiny_run, resume=True))
    assert config_changes(saved_config(path), same) == []
    assert config_changes(old, same) == ["strategy.block: '<unset>' → 1"]  # what the raw file alone would say
    old["strategy"]["removed_field"] = 1  # a field this version no longer has: compared as written
    path.write_text(json.dumps(old))
    assert "strategy.removed_field: 1 → '<unset>'" in config_changes(saved_config(path), same)


def test_a_checkpoint_of_another_task_is_refused_naming_both_feature_sets(tiny_run):
    ckpt = read_progress(tiny_run)["checkpoints"]["1"]
    with pytest.raises(DatasetMismatchError, match=r"observation\.environment_state: the policy wants \(7,\), the "
                       r"scene gives \(14,\).*Policy features: .*Scene features: "):
        evaluate(ckpt, SceneSettings(task="insertion", episode_length=5), EvalSettings(episodes=1), seed=0)


def test_resume_after_kill(tmp_path):
    """Kill `lerobot-dagger run` inside round 1; `--resume=true` finishes it without losing or redoing data."""
    out = tmp_path / "killed"
    cfg = tiny_run_config(out, rounds=1, train=TrainSettings(steps=30, batch_size=4, log_freq=10))
    cfg_path = tmp_path / "cfg.json"
    save_config(cfg, cfg_path)
    cmd = [sys.executable, "-m", "lerobot_dagger.cli", "run", f"--config_path={cfg_path}"]
    env = os.environ | {"PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and proc.poll() is None:
            progress = out / "progress.json"
            if progress.exists() and json.loads(progress.read_text())["completed_rounds"] == [0]:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the run ended before it could be killed"
        time.sleep(1.0)  # inside round 1 (collecting or training)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert read_progress(out)["completed_rounds"] == [0], "killed after round 1 had completed"
    before = read_episode_table(out / "dataset")
    assert (before.dagger_round == 0).sum() == 2
    resumed = subprocess.run(cmd + ["--resume=true"], env=env, capture_output=True, text=True, timeout=400)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    table = read_episode_table(out / "dataset")
    assert round_table(table)["episodes"].tolist() == [2, 2]
    assert table.seed.is_unique
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1]
    assert "round 1: success" in resumed.stdout


def test_live_view_during_collection(tiny_run, tmp_path):
    """`--viz=true`: the live view shows the frames as they are recorded (saved to .rrd when headless)."""
    ckpt = read_progress(tiny_run)["checkpoints"]["1"]
    root = tmp_path / "ds"
    with LiveView("lerobot_dagger_test", save_path=tmp_path / "live.rrd", spawn=True) as live:
        counts = collect_round(
            root,
            scene=SceneSettings(episode_length=12),
            collection=CollectionSettings(),
            strategy=HGDAggerConfig(threshold=0.05, release_threshold=0.02),
            round_index=1,
            seeds=[1, 2],
            checkpoint=ckpt,
            live=live,
        )
    logged = read_entities(tmp_path / "live.rrd")
    assert len(logged["control/intervention"]["scalars"]) == counts["frames"] == 24
    assert {k for k in logged if k.startswith("gate/threshold/")} == {
        "gate/threshold/threshold",
        "gate/threshold/release_threshold",
    }


def test_camera_observations_end_to_end(tmp_path):
    """Pixels: video recording, ACT with an image backbone through LeRobot's trainer, evaluation from frames."""
    scene = SceneSettings(
        obs_type="pixels_agent_pos", cameras=["top"], observation_height=48, observation_width=64, episode_length=10
    )
    out = run(tiny_run_config(tmp_path / "pix", scene=scene, rounds=0, eval_episodes=1))
    info = json.loads((out / "dataset/meta/info.json").read_text())
    assert info["features"]["observation.images.top"]["dtype"] == "video"
    assert "observation.environment_state" not in info["features"]
    assert list((out / "dataset/videos/observation.images.top").rglob("*.mp4"))
    config = json.loads(
        (Path(json.loads((out / "metrics.jsonl").read_text())["checkpoint"]) / "config.json").read_text()
    )
    assert "observation.images.top" in config["input_features"]


def test_stock_lerobot_eval_runs_our_env_and_checkpoints(tiny_run, tmp_path):
    """`lerobot-eval --env.type=aloha_dagger --env.discover_packages_path=lerobot_dagger.envs` on a loop checkpoint."""
    ckpt = read_progress(tiny_run)["checkpoints"]["1"]
    cmd = [
        str(Path(sys.executable).with_name("lerobot-eval")),
        f"--policy.path={ckpt}",
        "--policy.device=cpu",
        "--env.type=aloha_dagger",
        "--env.task=TransferCube-v0",
        "--env.obs_type=state",
        "--env.episode_length=10",
        "--env.discover_packages_path=lerobot_dagger.envs",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={tmp_path / 'eval'}",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=os.environ | {"MUJOCO_GL": "egl"})
    assert out.returncode == 0, out.stderr[-3000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1


_TINY_RUN = ["--scene.episode_length=15", "--initial_demos=1", "--rounds=1", "--episodes_per_round=1",
             "--eval.episodes=1", "--eval.num_envs=1", "--collection.num_envs=1", "--train.steps=2",
             "--train.round_steps=1", "--train.batch_size=4", "--train.num_workers=0"]
_TINY_POLICY = {
    "act": TINY_ACT_ARGS,
    "diffusion": ["--policy.horizon=8", "--policy.n_action_steps=4", "--policy.drop_n_last_frames=3",
                  "--policy.down_dims=[16,32]", "--policy.diffusion_step_embed_dim=16", "--policy.n_groups=4",
                  "--policy.device=cpu"],
}
_PRESETS = sorted(p.name for p in (Path(__file__).resolve().parents[1] / "configs").glob("*.yaml")
                  if not p.name.startswith(("study", "demo")))


@pytest.mark.parametrize("preset", _PRESETS)
def test_every_preset_runs_end_to_end_at_tiny_size(tmp_path, preset):
    """Each shipped preset (its scene, cameras, expert options, post-success steps, strategy, view, policy type)
    runs through the loop with its sizes shrunk; the GPU ones on CPU, without downloading backbone weights."""
    path = Path(__file__).resolve().parents[1] / "configs" / preset
    policy_type = load_config(path).policy.type
    scene = ["--scene.observation_height=48", "--scene.observation_width=64"] if "gpu" in preset else []
    cfg = load_config(path, [*_TINY_RUN, *_TINY_POLICY[policy_type], *scene, f"--output_dir={tmp_path / 'run'}"])
    out = run(cfg)
    table = read_episode_table(out / "dataset")
    assert round_table(table)["episodes"].tolist() == [1, 1]
    task = {"insertion": "Insert the peg into the socket"}.get(cfg.scene.task)
    if task is not None:
        assert table["task"].unique().tolist() == [task]
    assert [json.loads(line)["round"] for line in (out / "metrics.jsonl").read_text().splitlines()] == [0, 1]
    info = json.loads((out / "dataset" / "meta" / "info.json").read_text())
    cameras = [k for k in info["features"] if k.startswith("observation.images.")]
    assert cameras == ([f"observation.images.{c}" for c in cfg.scene.cameras]
                       if cfg.scene.obs_type != "state" else [])


@pytest.mark.parametrize(("name", "resumed"), [
    ("thrifty_dagger", True), ("ensemble_dagger", False), ("safe_dagger", False), ("lazy_dagger", False),
])
def test_gated_strategy_runs_end_to_end(tmp_path, name, resumed):
    """Round 1 is collected under the gate fit after round 0 (its hash recorded with every episode, also when the
    gate is reloaded by `--resume=true`: for the one with the most state, thrifty's Q network and online refits, the
    run stops after round 0 and is resumed for round 1), round 1's gate is fit, and the metrics report the gate's
    numbers. (A real SIGKILL and resume: `test_resume_after_kill`.)"""
    from lerobot_dagger.gating.bundle import GateBundle, bundle_hash

    out = tmp_path / name
    cfg = tiny_run_config(out, strategy=tiny_gated_strategy(name), eval_episodes=1)
    if resumed:
        run(tiny_run_config(out, strategy=tiny_gated_strategy(name), eval_episodes=1, rounds=0))
        cfg.resume = True
    run(cfg)
    progress = read_progress(out)
    assert progress["completed_rounds"] == [0, 1] and set(progress["gates"]) == {"0", "1"}
    gate0 = GateBundle.load(progress["gates"]["0"], name)
    table = read_episode_table(out / "dataset")
    extras = [json.loads(e) for e in table[table.dagger_round == 1]["extra"]]
    assert len(extras) == 2 and {e["gate_hash"] for e in extras} == {bundle_hash(progress["gates"]["0"])}
    assert all(e["gate_stats"]["steps"] > 0 for e in extras)
    if name == "ensemble_dagger":
        assert len(gate0.members) == 1 and Path(gate0.members[0], "model.safetensors").is_file()
    row = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()][1]
    assert row["gate_steps"] == sum(e["gate_stats"]["steps"] for e in extras)
    assert 0 <= row["gate_fraction_gated"] <= 1 and "gate_auroc" in row and row["gate_next"]
    frames = data_frames(out / "dataset")
    round1 = frames[frames[schema.DAGGER_ROUND] == 1]
    assert np.isfinite(round1[schema.GATE_SCORE].to_numpy(np.float64)).all()


def test_a_run_resumed_under_a_gated_strategy_fits_the_missing_gate(tiny_run, tmp_path):
    """Rounds completed by another strategy (here β-DAgger's rounds 0-1) continue under `safe_dagger`: the gate of
    the last completed round is fit on resume, and round 2 is collected under it."""
    import shutil

    from lerobot_dagger.gating.bundle import bundle_hash

    out = tmp_path / "continued"
    shutil.copytree(tiny_run, out)
    run(tiny_run_config(out, strategy=tiny_gated_strategy("safe_dagger"), rounds=2, eval_episodes=1, resume=True,
                        resume_force=True))  # another strategy: a deliberate change of the run's config
    progress = read_progress(out)
    assert progress["completed_rounds"] == [0, 1, 2] and set(progress["gates"]) == {"1", "2"}
    table = read_episode_table(out / "dataset")
    extras = [json.loads(e) for e in table[table.dagger_round == 2]["extra"]]
    assert {e["gate_hash"] for e in extras} == {bundle_hash(progress["gates"]["1"])}


def test_a_cross_fitted_gate_is_fit_on_the_fold_policies_discrepancies(tiny_run, tmp_path):
    """With `cross_fit.folds=2` the gate of round 1 (fit on resume, 4 episodes) trains two fold policies, and its τ
    is the quantile of their discrepancies on the episodes each was not trained on, not of the round's policy on
    its own training frames; round 2's gate has its own fold policies (warm-started from round 1's), each trained
    `steps_fraction` of its round's steps (rounded up)."""
    import shutil

    from lerobot_dagger.gating.bundle import GateBundle
    from lerobot_dagger.gating.frames import CrossFitSettings, load_frame_set
    from lerobot_dagger.gating.thresholds import upper_quantile
    from lerobot_dagger.policy_runner import PolicyRunner

    out = tmp_path / "cross_fit"
    shutil.copytree(tiny_run, out)
    strategy = tiny_gated_strategy("safe_dagger")
    strategy.cross_fit = CrossFitSettings(folds=2, steps_fraction=0.5)
    run(tiny_run_config(out, strategy=strategy, rounds=2, eval_episodes=1, resume=True, resume_force=True))
    progress = read_progress(out)
    gate1, gate2 = (GateBundle.load(progress["gates"][r], "safe_dagger") for r in ("1", "2"))
    assert [Path(f).parent.parent.parent.name for f in gate1.folds] == ["fold_00", "fold_01"]
    # train.steps=4 from scratch (round 1's folds), round_steps=3 warm-started (round 2's), the policy itself 3
    assert [int(Path(f).parent.name) for f in gate1.folds + gate2.folds] == [2, 2, 2, 2]
    assert int(Path(progress["checkpoints"]["2"]).parent.name) == 3
    assert all(Path(f, "model.safetensors").is_file() for f in gate1.folds + gate2.folds)
    assert gate1.folds != gate2.folds
    frames = load_frame_set(out / "dataset", [0, 1, 2, 3], PolicyRunner(progress["checkpoints"]["1"]), None,
                            [PolicyRunner(f) for f in gate1.folds])
    labeled = frames.labeled
    assert gate1.thresholds["tau"] == pytest.approx(upper_quantile(frames.discrepancy[labeled], 0.2))
    assert not np.allclose(frames.discrepancy[labeled], frames.in_sample_discrepancy[labeled])
    assert gate1.metrics["discrepancy_heldout_median"] == pytest.approx(np.median(frames.discrepancy[labeled]))


def test_more_folds_than_round0_episodes_are_refused_before_anything_is_written(tmp_path):
    from lerobot_dagger.gating.frames import CrossFitSettings

    strategy = tiny_gated_strategy("lazy_dagger")
    strategy.cross_fit = CrossFitSettings(folds=3)
    with pytest.raises(ConfigError, match="cross_fit.folds=3"):
        run(tiny_run_config(tmp_path / "out", strategy=strategy))
    assert not (tmp_path / "out").exists()


def test_a_gated_strategy_plans_with_a_policy_that_reads_an_observation_window(tmp_path):
    """ThriftyDAgger (its gate fit on dataset windows, doubt from diffusion's sampling at the rollout's windows, the
    Q network on the state) with a diffusion learner reading two observations: round 1 is collected under round 0's
    gate, gated where its scores say, and round 1's gate is fit."""
    from lerobot_dagger.gating.bundle import GateBundle

    out = tmp_path / "out"
    run(tiny_run_config(out, strategy=tiny_gated_strategy("thrifty_dagger"), policy=tiny_diffusion(),
                        eval_episodes=1))
    progress = read_progress(out)
    assert progress["completed_rounds"] == [0, 1] and set(progress["gates"]) == {"0", "1"}
    gate0 = GateBundle.load(progress["gates"]["0"], "thrifty_dagger")
    frames = data_frames(out / "dataset")
    round1 = frames[frames[schema.DAGGER_ROUND] == 1]
    scores = round1[schema.GATE_SCORE].to_numpy(np.float64)
    assert np.isfinite(scores).all() and scores.std() > 0  # novelty: the spread of diffusion's samples
    assert np.isfinite(list(gate0.thresholds.values())).all()


def test_reevaluation_evaluates_each_round_once_and_resumes_from_its_cache(tiny_run):
    """Every round's checkpoint on more held-out seeds, in round order, cached in the run's folder; a second call
    evaluates nothing again, and a cache cut short (a killed benchmark) is completed with the missing round only."""
    from lerobot_dagger.config import EvalSettings
    from lerobot_dagger.evaluate import eval_seeds, evaluate
    from lerobot_dagger.reevaluation import reevaluate_run, reevaluation_cache

    cfg = tiny_run_config(tiny_run)
    settings = EvalSettings(episodes=3)
    rows = reevaluate_run(tiny_run, cfg.scene, settings, seed=cfg.seed)
    checkpoints = read_progress(tiny_run)["checkpoints"]
    assert [r["round"] for r in rows] == [0, 1] and [r["checkpoint"] for r in rows] == [checkpoints["0"],
                                                                                       checkpoints["1"]]
    assert all(r["n_eval_episodes"] == 3 for r in rows)
    metrics = [json.loads(line) for line in (tiny_run / "metrics.jsonl").read_text().splitlines()]
    assert [r["cumulative_expert_labels"] for r in rows] == [m["cumulative_expert_labels"] for m in metrics]
    direct = evaluate(checkpoints["1"], cfg.scene, settings, seed=cfg.seed, progress=False)
    assert rows[1]["eval_successes"] == direct.successes and direct.seeds == tuple(eval_seeds(cfg.seed, 3))
    cache = reevaluation_cache(tiny_run, 3)
    lines = cache.read_text().splitlines()
    assert len(lines) == 2 and reevaluate_run(tiny_run, cfg.scene, settings, seed=cfg.seed) == rows
    assert cache.read_text().splitlines() == lines  # nothing evaluated again
    cache.write_text(lines[0] + "\n")
    assert reevaluate_run(tiny_run, cfg.scene, settings, seed=cfg.seed) == rows
    assert cache.read_text().splitlines() == lines


def test_forks_of_one_round0_reevaluate_it_once_in_their_source(tmp_path, monkeypatch):
    """Runs forked from a shared round 0 that had no re-evaluation yet: the first fork's re-evaluation evaluates the
    source's round 0 (cached in the source) and its own round 1, the second fork only its round 1, and both carry
    the source's round-0 result; a fork whose round-0 weights no longer match its source's evaluates its own."""
    import lerobot_dagger.reevaluation as reevaluation

    evaluated = []

    def counting(checkpoint, *args, **kwargs):
        evaluated.append(checkpoint)
        return evaluate(checkpoint, *args, **kwargs)

    monkeypatch.setattr(reevaluation, "evaluate", counting)
    base = run(tiny_run_config(tmp_path / "round0", rounds=0, eval_episodes=1))
    forks = [run(tiny_run_config(tmp_path / name, strategy=HGDAggerConfig(), eval_episodes=1, round0_from=base))
             for name in ("a", "b", "c")]
    forks, third = forks[:2], forks[2]
    scene, settings = SceneSettings(episode_length=20), EvalSettings(episodes=2)
    source_ckpt = read_progress(base)["checkpoints"]["0"]
    rows = [reevaluation.reevaluate_run(f, scene, settings, seed=0) for f in forks]
    own = [read_progress(f)["checkpoints"] for f in forks]
    assert evaluated == [source_ckpt, own[0]["1"], own[1]["1"]]
    (source_row,) = reevaluation.reevaluate_run(base, scene, settings, seed=0)
    assert len(evaluated) == 3  # cached in the source
    fields = ("success_rate", "eval_successes", "n_eval_episodes", "mean_max_reward_stage")
    for r, o in zip(rows, own, strict=True):
        assert r[0]["checkpoint"] == o["0"] and all(r[0][k] == source_row[k] for k in fields)

    # The source's weights replaced: the third fork's round 0 is no longer the source's bytes
    weights = Path(source_ckpt) / "model.safetensors"
    weights.write_bytes((Path(own[0]["1"]) / "model.safetensors").read_bytes())
    evaluated.clear()
    reevaluation.reevaluate_run(third, scene, settings, seed=0)
    assert evaluated == [read_progress(third)["checkpoints"]["0"], read_progress(third)["checkpoints"]["1"]]


def test_a_run_started_from_another_runs_round0_continues_as_if_it_had_run_it(tmp_path):
    """`round0_from`: the copied round 0 (dataset, policy, metrics row, cached re-evaluation) is the source's, and
    round 1 collected from it equals round 1 of the same run made from scratch, frame for frame."""
    from lerobot_dagger.reevaluation import reevaluate_run

    base = run(tiny_run_config(tmp_path / "round0", rounds=0, eval_episodes=1))
    reevaluate_run(base, SceneSettings(episode_length=20), EvalSettings(episodes=1), seed=0)
    forked = run(tiny_run_config(tmp_path / "hg", strategy=HGDAggerConfig(), eval_episodes=1, round0_from=base))
    alone = run(tiny_run_config(tmp_path / "hg_alone", strategy=HGDAggerConfig(), eval_episodes=1))

    progress = read_progress(forked)
    assert progress["completed_rounds"] == [0, 1]
    assert progress["checkpoints"]["0"].startswith(str(forked / "train" / "round_00"))
    src_ckpt, ckpt = Path(read_progress(base)["checkpoints"]["0"]), Path(progress["checkpoints"]["0"])
    assert (ckpt / "model.safetensors").read_bytes() == (src_ckpt / "model.safetensors").read_bytes()
    rows = [json.loads(line) for line in (forked / "metrics.jsonl").read_text().splitlines()]
    src_row = json.loads((base / "metrics.jsonl").read_text())
    assert rows[0] == src_row | {"run": "hg", "strategy": "hg_dagger", "checkpoint": str(ckpt)}
    cache = [json.loads(line) for line in (forked / "reeval_1.jsonl").read_text().splitlines()]
    assert [c["checkpoint"] for c in cache] == [str(ckpt)]
    table = read_episode_table(forked / "dataset")
    assert table.loc[table.dagger_round == 1, "strategy"].unique().tolist() == ["hg_dagger"]

    a, b = data_frames(forked / "dataset"), data_frames(alone / "dataset")
    columns = ["episode_index", "frame_index", "dagger_round", "action", "observation.state",
               schema.CONTROL_SOURCE, schema.EXPERT_LABELED]
    assert len(a) == len(b) and (a.dagger_round == 1).any()
    for c in columns:
        assert np.array_equal(np.stack(a[c].to_numpy()), np.stack(b[c].to_numpy())), c
    assert [r["cumulative_expert_labels"] for r in rows] == [
        json.loads(line)["cumulative_expert_labels"] for line in (alone / "metrics.jsonl").read_text().splitlines()]
    # resumed for one more round without naming its source again: the run keeps where its round 0 came from
    run(tiny_run_config(forked, strategy=HGDAggerConfig(), eval_episodes=1, rounds=2, resume=True))
    assert read_progress(forked)["completed_rounds"] == [0, 1, 2]
    assert json.loads((forked / "config.json").read_text())["round0_from"] == str(base)


def test_round0_from_refuses_a_source_it_cannot_stand_for_before_writing(tiny_run, tmp_path):
    """A source with later rounds, one without round 0, or one made with a config round 0 depends on: refused,
    naming the field, and nothing is written."""
    with pytest.raises(ConfigError, match=r"rounds \[1\].*--rounds=0"):
        run(tiny_run_config(tmp_path / "a", round0_from=tiny_run))
    base = run(tiny_run_config(tmp_path / "round0", rounds=0, eval_episodes=1))
    with pytest.raises(ConfigError, match=r"policy\.dim_model: 32 → 16"):
        run(tiny_run_config(tmp_path / "b", policy=tiny_act(dim_model=16), round0_from=base))
    with pytest.raises(ConfigError, match="expected a run folder with a completed round 0 .no progress.json"):
        run(tiny_run_config(tmp_path / "c", round0_from=tmp_path / "nothing"))
    assert not any(p.name in {"a", "b", "c"} or p.name.endswith(".fork") for p in tmp_path.iterdir())


def test_forks_of_one_round0_train_its_fold_policies_once(tmp_path, monkeypatch):
    """Gated forks of one round 0 with the same cross-fitting: the first trains the round-0 fold policies in the
    source's `train/round_00/extras`, a second (another strategy) copies them into its own folder without training
    (the same weights); a cached policy a kill left without its `extra.json` is trained again, the other reused."""
    import lerobot_dagger.gate_training as gate_training
    from lerobot_dagger.gating.bundle import GateBundle
    from lerobot_dagger.gating.frames import CrossFitSettings

    trained = []
    train_policy = gate_training.train_policy

    def counting(root, *, output_dir, **kwargs):
        trained.append(Path(output_dir))
        return train_policy(root, output_dir=output_dir, **kwargs)

    monkeypatch.setattr(gate_training, "train_policy", counting)

    def fork(name: str, strategy: str) -> tuple[Path, list[str]]:
        gated = tiny_gated_strategy(strategy)
        gated.cross_fit = CrossFitSettings(folds=2, steps_fraction=0.5)
        out = run(tiny_run_config(tmp_path / name, strategy=gated, eval_episodes=1, round0_from=base))
        return out, GateBundle.load(read_progress(out)["gates"]["0"]).folds

    base = run(tiny_run_config(tmp_path / "round0", rounds=0, eval_episodes=1))
    shared = base / "train" / "round_00" / gate_training.SHARED_EXTRAS
    a, folds_a = fork("a", "safe_dagger")
    assert [p.parent for p in trained] == [shared, shared] + [a / "train" / "round_01" / "folds"] * 2
    trained.clear()
    b, folds_b = fork("b", "lazy_dagger")
    assert [p.parent for p in trained] == [b / "train" / "round_01" / "folds"] * 2  # round 0's copied, not trained
    assert all(f.startswith(str(b / "train" / "round_00" / "folds")) for f in folds_b)
    for fa, fb in zip(folds_a, folds_b, strict=True):
        assert Path(fa, "model.safetensors").read_bytes() == Path(fb, "model.safetensors").read_bytes()
    assert int(Path(folds_b[0]).parent.name) == 2  # half of train.steps=4

    cached = sorted(p for p in shared.iterdir() if p.is_dir())
    assert len(cached) == 2
    (cached[1] / gate_training.EXTRA_JSON).unlink()  # as a kill during its training leaves it
    trained.clear()
    fork("c", "safe_dagger")
    assert [p for p in trained if p.parent == shared] == [cached[1]]
    assert not (a / "train" / "round_00" / gate_training.SHARED_EXTRAS).exists()

    cfg = tiny_run_config(base)
    key = dict(dataset_root=base / "dataset", weights={0: 1.0}, settings=cfg.train, seed=100, init_from=None,
               policy=cfg.policy, rounds=[0])
    assert gate_training.extra_key(**key) == gate_training.extra_key(**key)
    for change in ({"weights": {1: 1.0}}, {"seed": 101}, {"settings": TrainSettings(steps=5)},
                   {"policy": tiny_act(dim_model=16)}, {"init_from": read_progress(base)["checkpoints"]["0"]}):
        assert gate_training.extra_key(**key | change) != gate_training.extra_key(**key), change
