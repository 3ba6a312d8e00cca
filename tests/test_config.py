"""The stage settings and the presets: every preset parses and validates; bad values are refused naming the field."""

from __future__ import annotations

from pathlib import Path

import pytest
from fixtures import tiny_run_config

from lerobot_dagger import cli
from lerobot_dagger.config import (
    CollectionSettings,
    CostSettings,
    EvalSettings,
    ExpertSettings,
    SceneSettings,
    TrainSettings,
)
from lerobot_dagger.errors import ConfigError
from lerobot_dagger.loop import load_config
from lerobot_dagger.strategies import DAggerConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.mark.parametrize("path", sorted(p for p in CONFIGS.glob("*.yaml") if not p.name.startswith("study")),
                         ids=lambda p: p.name)
def test_every_preset_parses(path):  # the study's config is checked with the study (tests/test_benchmarks.py)
    cfg = load_config(path)
    cfg.validate()
    assert cfg.policy.type in ("act", "diffusion") and cfg.policy.push_to_hub is False


def test_bad_config_values(capsys):
    with pytest.raises(ConfigError, match=r"beta must be in \[0, 1\], got 1.5"):
        tiny_run_config(Path("/tmp/never"), strategy=DAggerConfig(beta=1.5)).validate()
    with pytest.raises(ConfigError, match="Unknown task 'cube'"):
        tiny_run_config(Path("/tmp/never"), scene=SceneSettings(task="cube")).validate()
    with pytest.raises(ConfigError, match="output_dir is required"):
        tiny_run_config(None).validate()
    with pytest.raises(ConfigError, match="initial_demos=0 is invalid"):
        tiny_run_config(Path("/tmp/never"), initial_demos=0).validate()
    with pytest.raises(ConfigError, match="train.round_steps=0 is invalid"):
        tiny_run_config(Path("/tmp/never"), train=TrainSettings(round_steps=0)).validate()

    with pytest.raises(SystemExit) as bad:  # draccus / argparse: exit 2 with the choices listed
        cli.main(["run", "--output_dir=/tmp/x", "--strategy.type=dagr"])
    assert bad.value.code == 2 and "invalid choice: 'dagr'" in capsys.readouterr().err
    assert cli.main(["collect", "--root=/tmp/does-not-exist"]) == 2
    assert "must be an existing LeRobot dataset" in capsys.readouterr().err


@pytest.mark.parametrize(
    "settings, match",
    [
        (SceneSettings(obs_type="rgb"), "scene.obs_type='rgb'"),
        (SceneSettings(cameras=["wrist"]), r"Unknown camera\(s\) \['wrist'\]"),
        (SceneSettings(episode_length=0), "scene.episode_length=0"),
        (ExpertSettings(noise_std=-0.1), "expert.noise_std=-0.1"),
        (ExpertSettings(skill=0.0), "expert.skill=0.0"),
        (CollectionSettings(num_envs=0), "collection.num_envs=0"),
        (CollectionSettings(post_success_steps=-1), "collection.post_success_steps=-1"),
        (CollectionSettings(expert=ExpertSettings(delay_steps=-2)), "expert.delay_steps=-2"),
        (TrainSettings(steps=0), "train.steps=0"),
        (TrainSettings(batch_size=True), "train.batch_size=True"),
        (EvalSettings(episodes=0), "eval.episodes=0"),
        (EvalSettings(num_envs=-1), "eval.num_envs=-1"),
        (CostSettings(trajectory_factor=0.0), "cost.trajectory_factor=0.0"),
        (CostSettings(trajectory_factor=-0.2), "cost.trajectory_factor=-0.2"),
        (CostSettings(state_query=float("inf")), "cost.state_query=inf"),
    ],
)
def test_stage_settings_refuse_bad_values_naming_the_field(settings, match):
    with pytest.raises(ConfigError, match=match):
        settings.validate()


def test_cost_model_prices_queries_and_trajectory_frames():
    cost = CostSettings(state_query=1.0, trajectory_factor=0.25)
    assert cost.cost(400) == 100.0  # a 400-frame demonstration
    assert cost.cost(20, state_queries=1) == 1.0 + 0.25 * 19  # one queried state and its chunk's continuation
    assert cost.cost(3, state_queries=3) == 3.0  # isolated single-frame queries
    with pytest.raises(ValueError, match="state_queries=5"):
        cost.cost(3, state_queries=5)


def test_warm_started_trainings_take_their_own_step_count():
    assert TrainSettings(steps=30, round_steps=7).steps_for(warm_started=True) == 7
    assert TrainSettings(steps=30, round_steps=7).steps_for(warm_started=False) == 30
    assert TrainSettings(steps=30).steps_for(warm_started=True) == 30


def test_the_default_policy_is_the_presets_act():
    """`run` without a preset trains what the CPU presets measured (not ACT's defaults)."""
    default = load_config(CONFIGS / "transfer_cube_cpu.yaml").policy
    from lerobot_dagger.config import default_policy

    ours = default_policy()
    for field in (
        "dim_model", "dim_feedforward", "n_heads", "n_encoder_layers", "n_decoder_layers", "chunk_size",
        "n_action_steps", "optimizer_lr", "normalization_mapping", "pretrained_backbone_weights", "use_vae",
    ):
        assert getattr(ours, field) == getattr(default, field), field
