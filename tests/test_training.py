"""`training`: real runs of LeRobot's trainer through `train_policy` and `lerobot-dagger train`: checkpoints, warm
starts, errors, diffusion, round selection, relative-action checkpoints. Policies are tiny, a few steps each.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from fixtures import (
    CHUNK,
    SEGMENTS_REPO_ID,
    stock_dataset,
    tiny_training_act,
)

from lerobot_dagger.config import TrainingViewConfig, TrainSettings
from lerobot_dagger.errors import CheckpointNotFoundError, ConfigError, DatasetMismatchError, DatasetNotFoundError
from lerobot_dagger.lerobot_compat.trainer import trainer_hooks
from lerobot_dagger.schema import dagger_features, observation_features
from lerobot_dagger.training import train_policy, training_episodes
from lerobot_dagger.training_view import TrainingView


def test_round_selection(dataset_root):
    assert training_episodes(dataset_root, None) is None
    assert training_episodes(dataset_root, [1, 2]) == [1, 2]
    assert training_episodes(dataset_root, [0]) == [0]
    with pytest.raises(ConfigError, match=r"rounds present: \[0, 1, 2\]"):
        training_episodes(dataset_root, [7])


def test_hooks_are_restored_even_on_error():
    import lerobot.scripts.lerobot_train as lt

    before = (lt.make_train_eval_datasets, lt.EpisodeAwareSampler, lt.update_policy)
    with pytest.raises(KeyError), trainer_hooks(lambda ds: ds, lambda view, first, last, seed: None):
        assert lt.EpisodeAwareSampler is not before[1]
        raise KeyError("boom")
    assert (lt.make_train_eval_datasets, lt.EpisodeAwareSampler, lt.update_policy) == before


# ---------------------------------------------------------------------------------------------------------------
# Real runs of LeRobot's trainer
# ---------------------------------------------------------------------------------------------------------------
def test_train_act_checkpoint_warm_start_and_errors(dataset_root, tmp_path):
    import lerobot.scripts.lerobot_train as lt
    from lerobot.policies.act.modeling_act import ACTPolicy
    from safetensors.torch import load_file

    names = (lt.make_train_eval_datasets, lt.EpisodeAwareSampler, lt.update_policy)
    view = TrainingViewConfig(mode="weighted", recency_decay=0.8)
    r1 = train_policy(
        dataset_root,
        repo_id=SEGMENTS_REPO_ID,
        policy=tiny_training_act(),
        output_dir=tmp_path / "r1",
        rounds=[1, 2],
        settings=TrainSettings(steps=3, batch_size=8, view=view, log_freq=1),
    )
    assert (lt.make_train_eval_datasets, lt.EpisodeAwareSampler, lt.update_policy) == names
    assert r1.steps == 3 and len(r1.losses) == 3 and np.isfinite(r1.final_loss) and r1.seconds > 0
    assert r1.num_frames == 30 + 50  # rounds 1 and 2 only
    assert r1.num_sampled_frames == 11 + 20  # their labelled frames
    assert r1.checkpoint_dir == (tmp_path / "r1" / "checkpoints" / "000003" / "pretrained_model").resolve()
    policy = ACTPolicy.from_pretrained(r1.checkpoint_dir)  # plain LeRobot loads it
    assert policy.config.type == "act" and policy.config.chunk_size == CHUNK
    train_cfg = json.loads((r1.checkpoint_dir / "train_config.json").read_text())
    assert train_cfg["dataset"]["episodes"] == [1, 2] and train_cfg["policy"]["push_to_hub"] is False
    # Normalization stats are the dataset's meta/stats.json (over all episodes).
    stats = json.loads((dataset_root / "meta" / "stats.json").read_text())
    norm = load_file(next(r1.checkpoint_dir.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")))
    assert np.allclose(norm["observation.state.mean"].numpy(), stats["observation.state"]["mean"], atol=1e-6)

    # Warm start: with a vanishing learning rate, the new checkpoint keeps the previous round's weights.
    r2 = train_policy(
        dataset_root,
        repo_id=SEGMENTS_REPO_ID,
        policy=tiny_training_act(optimizer_lr=1e-12),
        output_dir=tmp_path / "r2",
        settings=TrainSettings(steps=2, batch_size=8, view=TrainingViewConfig(mode="labels")),
        init_from=tmp_path / "r1",
    )
    w1, w2 = load_file(r1.checkpoint_dir / "model.safetensors"), load_file(r2.checkpoint_dir / "model.safetensors")
    assert w1.keys() == w2.keys() and all(torch.allclose(w1[k], w2[k], atol=1e-8) for k in w1)
    r3 = train_policy(
        dataset_root,
        repo_id=SEGMENTS_REPO_ID,
        policy=tiny_training_act(optimizer_lr=1e-12),
        output_dir=tmp_path / "r3",
        settings=TrainSettings(steps=1, batch_size=8),
        seed=1,
    )  # from scratch: other weights
    w3 = load_file(r3.checkpoint_dir / "model.safetensors")
    assert not all(torch.allclose(w1[k], w3[k], atol=1e-4) for k in w1)

    kw = dict(repo_id=SEGMENTS_REPO_ID, policy=tiny_training_act(), settings=TrainSettings(steps=1, batch_size=4))
    with pytest.raises(CheckpointNotFoundError):
        train_policy(dataset_root, output_dir=tmp_path / "x1", init_from=tmp_path / "nope", **kw)
    with pytest.raises(DatasetNotFoundError):
        train_policy(tmp_path / "no_dataset", output_dir=tmp_path / "x2", **kw)
    with pytest.raises(FileExistsError):
        train_policy(dataset_root, output_dir=tmp_path / "r1", **kw)
    with pytest.raises(ConfigError, match="rounds"):
        train_policy(dataset_root, output_dir=tmp_path / "x3", rounds=[9], **kw)
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    with pytest.raises(ConfigError, match="'act'"):
        train_policy(
            dataset_root,
            output_dir=tmp_path / "x4",
            init_from=r1.checkpoint_dir,
            **(kw | {"policy": DiffusionConfig(device="cpu", push_to_hub=False)}),
        )


def test_train_diffusion_tiny(dataset_root, tmp_path):
    pytest.importorskip("diffusers")
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    cfg = DiffusionConfig(
        n_obs_steps=2,
        horizon=8,
        n_action_steps=4,
        drop_n_last_frames=3,
        down_dims=(16, 32),
        kernel_size=3,
        n_groups=4,
        diffusion_step_embed_dim=16,
        num_train_timesteps=10,
        do_mask_loss_for_padding=True,
        pretrained_backbone_weights=None,
        device="cpu",
        push_to_hub=False,
    )
    r = train_policy(
        dataset_root,
        repo_id=SEGMENTS_REPO_ID,
        policy=cfg,
        output_dir=tmp_path / "diff",
        settings=TrainSettings(steps=2, batch_size=8, view=TrainingViewConfig(mode="labels")),
    )
    assert r.steps == 2 and np.isfinite(r.final_loss)
    policy = DiffusionPolicy.from_pretrained(r.checkpoint_dir)
    assert policy.config.horizon == 8 and policy.config.down_dims == (16, 32)


def test_cli_train(dataset_root, tmp_path, capsys, caplog):
    from lerobot_dagger import cli

    caplog.set_level("INFO")
    out = tmp_path / "cli_run"
    rc = cli.main(
        [
            "train",
            f"--dataset_root={dataset_root}",
            f"--output_dir={out}",
            f"--repo_id={SEGMENTS_REPO_ID}",
            "--policy.type=act",
            "--policy.dim_model=32",
            "--policy.n_heads=2",
            "--policy.dim_feedforward=64",
            "--policy.n_encoder_layers=1",
            "--policy.n_vae_encoder_layers=1",
            f"--policy.chunk_size={CHUNK}",
            f"--policy.n_action_steps={CHUNK}",
            "--policy.device=cpu",
            "--policy.pretrained_backbone_weights=null",
            "--rounds=[2]",
            "--train.view.mode=weighted",
            "--train.view.onset_window=5",
            "--train.steps=2",
            "--train.batch_size=4",
            "--train.scheduler.type=cosine_decay_with_warmup",
            "--train.scheduler.num_warmup_steps=0",
            "--train.scheduler.num_decay_steps=2",
            "--train.scheduler.peak_lr=1e-3",
            "--train.scheduler.decay_lr=1e-5",
        ]
    )
    assert rc == 0
    # The config once, in a file of the run, not as the trainer's ~150-line log dump.
    assert json.loads((out / "train_config.json").read_text())["policy"]["dim_model"] == 32
    printed = capsys.readouterr()
    assert "'dataset': {" not in printed.err + printed.out and "Training act on" in caplog.text
    result = json.loads(printed.out.strip().splitlines()[-1])
    assert result["steps"] == 2 and result["num_frames"] == 50
    checkpoint = Path(result["checkpoint_dir"])
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "act" and config["dim_model"] == 32
    # The schedule replaced ACT's constant LR preset: after its 2 decay steps the LR is at decay_lr / peak_lr of
    # the optimizer preset's (ACT's optimizer_lr).
    assert json.loads((checkpoint / "train_config.json").read_text())["scheduler"]["type"] == "cosine_decay_with_warmup"
    sched = json.loads((checkpoint.parent / "training_state" / "scheduler_state.json").read_text())
    assert sched["_last_lr"][0] == pytest.approx(sched["base_lrs"][0] * 1e-2)


def test_plain_dataset_without_dagger_columns(tmp_path):
    """A plain demo set (no DAgger columns) trains in mode "all"; the label modes and round selection refuse it."""
    from lerobot.datasets import LeRobotDataset

    features = observation_features(7) | {"action": dagger_features()["action"]}
    ds = LeRobotDataset.create(
        repo_id=SEGMENTS_REPO_ID, root=tmp_path / "plain", fps=50, features=features, robot_type="aloha",
        use_videos=False,
    )
    rng = np.random.default_rng(0)
    for _ in range(8):
        ds.add_frame(
            {
                "observation.state": rng.normal(size=14).astype(np.float32),
                "observation.environment_state": rng.normal(size=7).astype(np.float32),
                "action": rng.normal(size=14).astype(np.float32),
                "task": "t",
            }
        )
    ds.save_episode()
    ds.finalize()
    stock = stock_dataset(tmp_path / "plain")
    assert TrainingView(stock, TrainingViewConfig(mode="all")).frame_weights().sum() == 8
    with pytest.raises(DatasetMismatchError, match="expert_labeled"):
        TrainingView(stock, TrainingViewConfig(mode="labels"))
    with pytest.raises(DatasetMismatchError, match="dagger_round"):
        training_episodes(tmp_path / "plain", [0])


def test_relative_checkpoint_anchors_each_chunk_at_its_first_state(dataset_root, tmp_path):
    """The saved processors add the state back on the arm joints only, a chunk at a time; warm starts keep it."""
    from lerobot_dagger.envs import make_env
    from lerobot_dagger.policy_runner import PolicyRunner
    from lerobot_dagger.relative_actions import checkpoint_uses_relative_actions, relative_mask
    from lerobot_dagger.schema import MOTOR_NAMES

    rel = TrainSettings(steps=3, batch_size=8, relative_actions=True)
    r1 = train_policy(
        dataset_root, repo_id=SEGMENTS_REPO_ID, policy=tiny_training_act(n_action_steps=3), output_dir=tmp_path / "rel",
        settings=rel,
    )
    assert checkpoint_uses_relative_actions(r1.checkpoint_dir)
    norm = next(r1.checkpoint_dir.glob("policy_postprocessor_step_*_unnormalizer_processor.safetensors"))
    from safetensors.torch import load_file

    stats = json.loads((dataset_root / "meta" / "stats.json").read_text())
    action_mean = load_file(norm)["action.mean"].numpy()
    assert not np.allclose(action_mean, stats["action"]["mean"], atol=1e-3)  # relative stats, not the dataset's

    mask = relative_mask(MOTOR_NAMES)
    runner = PolicyRunner(r1.checkpoint_dir)
    raw = PolicyRunner(r1.checkpoint_dir)
    assert runner.relative_chunks
    for step in raw.postprocessor.steps:  # the same policy without the state added back
        if type(step).__name__ == "AbsoluteActionsProcessorStep":
            step.enabled = False
    env = make_env("transfer_cube", obs_type="state")
    obs, _ = env.reset(seed=3)
    for t in range(7):  # n_action_steps=3: chunks start at t = 0, 3, 6, each anchored at its first state
        if t % 3 == 0:
            anchor = obs["agent_pos"].copy()
        a, d = runner.act(obs), raw.act(obs)
        assert np.allclose(a[mask], d[mask] + anchor[mask], atol=1e-5), t
        assert np.array_equal(a[~mask], d[~mask])
        if t % 3:  # a queued action: not re-anchored at the current state
            assert not np.allclose(a[mask], d[mask] + obs["agent_pos"][mask], atol=1e-5), t
        obs, *_ = env.step(a)
    runner.reset()
    assert not runner._queue
    env.close()

    # Warm starts keep the representation (and the steps are not inserted twice); a mismatch is refused.
    r2 = train_policy(
        dataset_root,
        repo_id=SEGMENTS_REPO_ID,
        policy=tiny_training_act(n_action_steps=3),
        output_dir=tmp_path / "rel2",
        settings=TrainSettings(steps=1, batch_size=8, relative_actions=True),
        init_from=r1.checkpoint_dir,
    )
    pre = json.loads((r2.checkpoint_dir / "policy_preprocessor.json").read_text())["steps"]
    assert [s["registry_name"] for s in pre].count("relative_actions_processor") == 1
    with pytest.raises(ConfigError, match="relative_actions"):
        train_policy(
            dataset_root,
            repo_id=SEGMENTS_REPO_ID,
            policy=tiny_training_act(),
            output_dir=tmp_path / "x",
            settings=TrainSettings(steps=1, batch_size=8),
            init_from=r1.checkpoint_dir,
        )
    absolute = train_policy(
        dataset_root,
        repo_id=SEGMENTS_REPO_ID,
        policy=tiny_training_act(),
        output_dir=tmp_path / "abs",
        settings=TrainSettings(steps=1, batch_size=8),
    )
    assert not checkpoint_uses_relative_actions(absolute.checkpoint_dir)
    assert not PolicyRunner(absolute.checkpoint_dir).relative_chunks
    with pytest.raises(ConfigError, match="temporal_ensemble_coeff"):
        train_policy(
            dataset_root,
            repo_id=SEGMENTS_REPO_ID,
            policy=tiny_training_act(n_action_steps=1, temporal_ensemble_coeff=0.01),
            output_dir=tmp_path / "z",
            settings=TrainSettings(steps=1, batch_size=8, relative_actions=True),
        )
    with pytest.raises(ConfigError, match="relative_actions"):
        train_policy(
            dataset_root,
            repo_id=SEGMENTS_REPO_ID,
            policy=tiny_training_act(),
            output_dir=tmp_path / "y",
            settings=TrainSettings(steps=1, batch_size=8, relative_actions=True),
            init_from=absolute.checkpoint_dir,
        )


def test_a_saved_policy_config_loads_as_lerobot_parses_it_without_a_stray_temporary_file(tmp_path, monkeypatch):
    """`load_policy_config` gives what `PreTrainedConfig.from_pretrained` gives for a local checkpoint, and leaves
    the temporary folder as it found it (LeRobot 0.6.1's own leaves one `tmp*.json` per load)."""
    import tempfile

    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.act.configuration_act import ACTConfig

    from lerobot_dagger.lerobot_compat.policy_config import load_policy_config

    saved = ACTConfig(dim_model=32, chunk_size=7, n_action_steps=3, pretrained_backbone_weights=None, device="cpu",
                      push_to_hub=False)
    (tmp_path / "model").mkdir()
    saved._save_pretrained(tmp_path / "model")
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    loaded = load_policy_config(tmp_path / "model")
    assert list(scratch.iterdir()) == []
    reference = PreTrainedConfig.from_pretrained(tmp_path / "model")
    assert len(list(scratch.iterdir())) == 1  # what the stock path leaves behind, so the check above can fail
    assert type(loaded) is ACTConfig and loaded == reference
    assert (loaded.dim_model, loaded.chunk_size, loaded.n_action_steps) == (32, 7, 3)
    with pytest.raises(FileNotFoundError, match="config.json not found"):
        load_policy_config(tmp_path)
