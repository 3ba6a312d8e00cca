"""The DAgger loop end to end (tiny, in-process, real physics / dataset / LeRobot trainer), resume, presets."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
from lerobot.policies.act.configuration_act import ACTConfig

from lerobot_dagger import schema
from lerobot_dagger.collect import ExpertSpec, RolloutSpec, SceneConfig, iter_episodes, run_episode
from lerobot_dagger.errors import ConfigError
from lerobot_dagger.loop import RunConfig, TrainSettings, collection_seed, eval_seeds, load_config, run, save_config
from lerobot_dagger.rounds import read_episode_table, round_table
from lerobot_dagger.schema import ControlSource
from lerobot_dagger.strategies import DAggerConfig, Decision, HGDAggerConfig, Strategy

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
COSINE = CosineDecayWithWarmupSchedulerConfig(num_warmup_steps=0, num_decay_steps=4, peak_lr=1e-3, decay_lr=1e-5)


def tiny_act() -> ACTConfig:
    return ACTConfig(
        dim_model=32, dim_feedforward=64, n_heads=2, n_encoder_layers=1, n_decoder_layers=1, n_vae_encoder_layers=1,
        chunk_size=5, n_action_steps=5, optimizer_lr=1e-3, pretrained_backbone_weights=None, push_to_hub=False,
        device="cpu",
    )


def tiny_config(out: Path, **overrides) -> RunConfig:
    base = dict(
        output_dir=out, episode_length=20, initial_demos=2, rounds=1, episodes_per_round=2, eval_episodes=2,
        policy=tiny_act(), strategy=DAggerConfig(beta=0.5), train=TrainSettings(steps=4, warm_start_steps=3, batch_size=4, log_freq=2, scheduler=COSINE),
    )
    return RunConfig(**(base | overrides))


def frames_of(root: Path) -> pd.DataFrame:
    return pd.concat(pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet")))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "dagger"
    return run(tiny_config(out))


def test_tiny_run_layout_counts_and_labels(tiny_run):
    out = tiny_run
    table = read_episode_table(out / "dataset")
    rounds = round_table(table)
    assert rounds["dagger_round"].tolist() == [0, 1] and rounds["episodes"].tolist() == [2, 2]
    assert table.loc[table.dagger_round == 0, "strategy"].unique().tolist() == ["bc"]
    assert table.loc[table.dagger_round == 1, "strategy"].unique().tolist() == ["dagger"]
    assert table["seed"].tolist() == [collection_seed(0, 0, 0), collection_seed(0, 0, 1), collection_seed(0, 1, 0), collection_seed(0, 1, 1)]
    assert set(table["seed"]).isdisjoint(eval_seeds(0, 100))

    df = frames_of(out / "dataset")
    r0, r1 = df[df.dagger_round == 0], df[df.dagger_round == 1]
    # Demos: the expert acts, every frame is a label, no learner ran.
    assert (r0.control_source == int(schema.ControlSource.EXPERT)).all() and r0.expert_labeled.all()
    assert np.isnan(np.stack(r0.policy_action)).all()
    # β-DAgger: every visited state labelled by the expert; the executed action is the expert's or the learner's.
    assert r1.expert_labeled.all() and not r1.intervention.any()
    act, expert, executed, proposal = (np.stack(r1[k]) for k in ("action", "expert_action", "executed_action", "policy_action"))
    np.testing.assert_array_equal(act, expert)
    from_expert = r1.control_source.to_numpy() == int(schema.ControlSource.BETA_EXPERT)
    np.testing.assert_array_equal(executed[from_expert], expert[from_expert])
    np.testing.assert_array_equal(executed[~from_expert], proposal[~from_expert])
    assert 0.15 < from_expert.mean() < 0.85  # β = 0.5 over 40 steps

    metrics = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["round"] for m in metrics] == [0, 1]
    assert metrics[1]["cumulative_expert_labels"] == int(table.n_expert_labels.sum()) == 80
    for m in metrics:
        assert 0.0 <= m["success_ci_low"] <= m["success_rate"] <= m["success_ci_high"] <= 1.0
        assert m["n_eval_episodes"] == 2 and m["train_seconds"] > 0
        assert (Path(m["checkpoint"]) / "model.safetensors").is_file()
    # Round 0 trains `steps` from scratch; the warm-started round fine-tunes `warm_start_steps`.
    assert [m["train_steps"] for m in metrics] == [4, 3]
    for m in metrics:  # the run's LR schedule reached LeRobot's trainer in every round
        train_cfg = json.loads((Path(m["checkpoint"]) / "train_config.json").read_text())
        assert train_cfg["scheduler"]["type"] == "cosine_decay_with_warmup" and not train_cfg["use_policy_training_preset"]
    assert (out / "success_vs_labels.png").stat().st_size > 0
    assert load_config(out / "config.json").strategy.beta == 0.5


def test_run_refuses_existing_output_without_resume(tiny_run):
    with pytest.raises(FileExistsError, match="--resume=true"):
        run(tiny_config(tiny_run))


def test_handover_resets_the_learner_queue(tiny_run):
    """With chunking, a handover drops the queued chunk: the learner re-plans right after every switch."""
    from lerobot_dagger.collect import PolicyRunner

    ckpt = json.loads((tiny_run / "progress.json").read_text())["checkpoints"]["1"]
    runner = PolicyRunner(ckpt)
    resets = []
    original = runner.reset
    runner.reset = lambda: (resets.append(True), original())[1]
    scene = SceneConfig(episode_length=30)
    env = scene.make_env()

    class Alternating(Strategy):  # hands control back and forth every 4 steps
        def reset(self, rng):
            self.t = 0

        def decide(self, policy_action, expert_action):
            self.t += 1
            expert = (self.t - 1) // 4 % 2 == 1
            return Decision(ControlSource.EXPERT if expert else ControlSource.POLICY, labeled=expert, intervention=expert)

    strategy = Alternating(HGDAggerConfig(), 1)
    result = run_episode(env, 3, strategy=strategy, expert=ExpertSpec().make("transfer_cube"), policy=runner,
                         features=schema.observation_features(7) | schema.dagger_features())
    sources = [bool(f[schema.INTERVENTION][0]) for f in result.frames]
    switches = sum(a != b for a, b in zip(sources, sources[1:]))
    assert switches == 7
    assert len(resets) == 1 + switches  # one reset at episode start, one per handover


def test_parallel_collection_gives_identical_episodes(tiny_run):
    ckpt = json.loads((tiny_run / "progress.json").read_text())["checkpoints"]["0"]
    features = schema.observation_features(7) | schema.dagger_features()
    spec = RolloutSpec(scene=SceneConfig(episode_length=15), strategy=DAggerConfig(beta=0.5), round_index=1,
                       checkpoint=ckpt, features=features)
    seeds = [11, 12, 13]
    serial = list(iter_episodes(spec, seeds, num_envs=1))
    parallel = list(iter_episodes(spec, seeds, num_envs=2))
    assert [r.seed for r in parallel] == seeds
    for a, b in zip(serial, parallel, strict=True):
        assert a.length == b.length
        for fa, fb in zip(a.frames, b.frames, strict=True):
            for key in fa:
                np.testing.assert_array_equal(fa[key], fb[key])


def test_resume_after_kill(tmp_path):
    """Kill `lerobot-dagger run` inside round 1; `--resume=true` finishes it without losing or redoing data."""
    out = tmp_path / "killed"
    cfg = tiny_config(out, rounds=2, episode_length=20, train=TrainSettings(steps=30, batch_size=4, log_freq=10))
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
    before = read_episode_table(out / "dataset")
    assert (before.dagger_round == 0).sum() == 2
    resumed = subprocess.run(cmd + ["--resume=true"], env=env, capture_output=True, text=True, timeout=400)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    table = read_episode_table(out / "dataset")
    assert round_table(table)["episodes"].tolist() == [2, 2, 2]
    assert table.seed.is_unique
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1, 2]
    assert "round 2: success" in resumed.stdout


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.name)
def test_every_preset_parses(path):
    cfg = load_config(path)
    cfg.validate()
    assert cfg.policy.type in ("act", "diffusion") and cfg.policy.push_to_hub is False


def test_bad_config_values():
    with pytest.raises(ConfigError, match=r"beta must be in \[0, 1\], got 1.5"):
        tiny_config(Path("/tmp/never"), strategy=DAggerConfig(beta=1.5)).validate()
    with pytest.raises(ConfigError, match="Unknown task 'cube'"):
        tiny_config(Path("/tmp/never"), task="cube").validate()
    with pytest.raises(ConfigError, match="output_dir is required"):
        tiny_config(None).validate()
    with pytest.raises(ConfigError, match="initial_demos must be >= 1"):
        tiny_config(Path("/tmp/never"), initial_demos=0).validate()
    with pytest.raises(ConfigError, match="train.warm_start_steps must be None or >= 1, got 0"):
        tiny_config(Path("/tmp/never"), train=TrainSettings(warm_start_steps=0)).validate()
    bad = subprocess.run([sys.executable, "-m", "lerobot_dagger.cli", "run", "--output_dir=/tmp/x", "--strategy.type=dagr"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "dagr" in bad.stderr
    missing = subprocess.run([sys.executable, "-m", "lerobot_dagger.cli", "collect", "--root=/tmp/does-not-exist"],
                             capture_output=True, text=True, timeout=120)
    assert missing.returncode != 0 and "must be an existing LeRobot dataset" in missing.stderr


def test_hg_dagger_labels_only_under_expert_control(tiny_run):
    from lerobot_dagger.collect import PolicyRunner
    from lerobot_dagger.strategies import make_strategy

    ckpt = json.loads((tiny_run / "progress.json").read_text())["checkpoints"]["1"]
    strategy = make_strategy(HGDAggerConfig(threshold=0.02, window=2, release_threshold=0.02, release_window=1,
                                            min_takeover_steps=3), 1)
    result = run_episode(SceneConfig(episode_length=40).make_env(), 5, strategy=strategy,
                         expert=ExpertSpec().make("transfer_cube"), policy=PolicyRunner(ckpt),
                         features=schema.observation_features(7) | schema.dagger_features())
    flags = np.array([f[schema.INTERVENTION][0] for f in result.frames])
    assert flags.any() and not flags[0]  # the gate needs `window`=2 steps above threshold first
    for f, expert_in_control in zip(result.frames, flags, strict=True):
        assert f[schema.EXPERT_LABELED][0] == expert_in_control
        np.testing.assert_array_equal(f[schema.EXECUTED_ACTION], f[schema.EXPERT_ACTION] if expert_in_control else f[schema.POLICY_ACTION])
        np.testing.assert_array_equal(f[schema.ACTION], f[schema.EXECUTED_ACTION])
        assert np.isfinite(f[schema.GATE_SCORE][0])


def test_live_view_during_collection(tiny_run, tmp_path):
    """`--viz=true`: the live view shows the frames as they are recorded (saved to .rrd when headless)."""
    from test_viz import _read

    from lerobot_dagger.loop import collect_round
    from lerobot_dagger.rerun_view import LiveView

    ckpt = json.loads((tiny_run / "progress.json").read_text())["checkpoints"]["1"]
    root = tmp_path / "ds"
    features = schema.observation_features(7) | schema.dagger_features()
    with LiveView("lerobot_dagger_test", save_path=tmp_path / "live.rrd", spawn=True) as live:
        counts = collect_round(root, scene=SceneConfig(episode_length=12), strategy=HGDAggerConfig(threshold=0.05, release_threshold=0.02),
                               round_index=1, seeds=[1, 2], checkpoint=ckpt, features=features, live=live)
    logged = _read(tmp_path / "live.rrd")
    assert len(logged["control/intervention"]["scalars"]) == counts["frames"] == 24
    assert {k for k in logged if k.startswith("gate/threshold/")} == {"gate/threshold/threshold", "gate/threshold/release_threshold"}


def test_same_seed_same_episode_with_a_noisy_operator():
    from lerobot_dagger.strategies import BCConfig, make_strategy

    features = schema.observation_features(7) | schema.dagger_features()
    scene = SceneConfig(episode_length=25)
    expert = ExpertSpec(noise_std=0.05).make("transfer_cube")

    def episode(seed):
        return run_episode(scene.make_env(), seed, strategy=make_strategy(BCConfig(), 0), expert=expert, features=features)

    a, b, c = episode(4), episode(4), episode(5)
    for fa, fb in zip(a.frames, b.frames, strict=True):
        np.testing.assert_array_equal(fa[schema.EXECUTED_ACTION], fb[schema.EXECUTED_ACTION])
    assert not np.allclose(a.frames[3][schema.EXECUTED_ACTION], c.frames[3][schema.EXECUTED_ACTION])


def test_camera_observations_end_to_end(tmp_path):
    """Pixels: video recording, ACT with an image backbone through LeRobot's trainer, evaluation from frames."""
    out = run(tiny_config(tmp_path / "pix", obs_type="pixels_agent_pos", cameras=["top"], observation_height=48,
                          observation_width=64, episode_length=10, rounds=0, eval_episodes=1))
    info = json.loads((out / "dataset/meta/info.json").read_text())
    assert info["features"]["observation.images.top"]["dtype"] == "video"
    assert "observation.environment_state" not in info["features"]
    assert list((out / "dataset/videos/observation.images.top").rglob("*.mp4"))
    config = json.loads((Path(json.loads((out / "metrics.jsonl").read_text())["checkpoint"]) / "config.json").read_text())
    assert "observation.images.top" in config["input_features"]


def test_unstable_simulation_ends_the_episode_not_the_run(tmp_path, monkeypatch):
    """A learner that commands violent jumps diverges MuJoCo: the episode ends early as a failure, frames kept."""
    from lerobot_dagger.strategies import BCConfig, make_strategy

    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory on warnings

    class Violent:  # a "policy" slamming joint targets across their whole range every step
        def __init__(self, env):
            self.rng, self.space = np.random.default_rng(0), env.unwrapped.action_space

        def reset(self):
            pass

        def act(self, obs):
            return self.rng.uniform(self.space.low, self.space.high).astype(np.float32)

    env = SceneConfig(task="insertion", episode_length=200).make_env()
    result = run_episode(env, 0, strategy=None, policy=Violent(env), features=schema.observation_features(14) | schema.dagger_features())
    assert result.unstable and not result.success
    assert 0 < result.length < 200 and len(result.frames) == result.length
    assert make_strategy(BCConfig(), 0)  # the module stays usable afterwards


def test_stock_lerobot_eval_runs_our_env_and_checkpoints(tiny_run, tmp_path):
    """`lerobot-eval --env.type=aloha_dagger --env.discover_packages_path=lerobot_dagger.envs` on a loop checkpoint."""
    ckpt = json.loads((tiny_run / "progress.json").read_text())["checkpoints"]["1"]
    cmd = [str(Path(sys.executable).with_name("lerobot-eval")), f"--policy.path={ckpt}", "--policy.device=cpu",
           "--env.type=aloha_dagger", "--env.task=TransferCube-v0", "--env.obs_type=state", "--env.episode_length=10",
           "--env.discover_packages_path=lerobot_dagger.envs", "--eval.n_episodes=1", "--eval.batch_size=1",
           f"--output_dir={tmp_path / 'eval'}"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=os.environ | {"MUJOCO_GL": "egl"})
    assert out.returncode == 0, out.stderr[-3000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1


def test_collection_goes_on_after_success():
    """Demos record `post_success_steps` past the first success (the handover's closing grip gets labels);
    the same episode without that budget ends at the success step; never past episode_length. (Evaluation, which
    runs no strategy, passes no budget: see `_Worker.run`.)"""
    from lerobot_dagger.strategies import BCConfig, make_strategy

    features = schema.observation_features(7) | schema.dagger_features()
    expert = ExpertSpec().make("transfer_cube")

    def demo(post, episode_length=400):
        env = SceneConfig(episode_length=episode_length).make_env()
        return run_episode(env, 0, strategy=make_strategy(BCConfig(), 0), expert=expert, features=features,
                           post_success_steps=post)

    at_success, after = demo(0), demo(7)
    assert at_success.success and after.success
    assert after.length == at_success.length + 7 == len(after.frames)
    for a, b in zip(at_success.frames, after.frames, strict=False):  # the same episode up to the success
        np.testing.assert_array_equal(a[schema.ACTION], b[schema.ACTION])
    # The frames after the success are expert labels with the receiving (left) gripper closed on the cube.
    assert all(f[schema.EXPERT_LABELED][0] for f in after.frames)
    assert all(f[schema.ACTION][6] < 0.5 for f in after.frames[at_success.length:])
    clipped = demo(1000, episode_length=at_success.length + 3)
    assert clipped.success and clipped.length == at_success.length + 3
    # Through the collection worker: it uses the scene's budget.
    scene = SceneConfig(post_success_steps=5)
    (collected,) = iter_episodes(RolloutSpec(scene=scene, strategy=BCConfig(), features=features), [0])
    assert collected.length == at_success.length + 5
    with pytest.raises(ConfigError, match="post_success_steps"):
        SceneConfig(post_success_steps=-1).validate_scene()
