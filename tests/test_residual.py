"""The residual policy types (`lerobot_dagger.policies`): a head on a frozen ACT / diffusion base, trained through the
loop's `--train.mode=residual` (stock `lerobot-train` / `lerobot-eval` on the type: the README's commands,
`test_readme.py`). Real tiny policies, real datasets, real rollouts."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from fixtures import SEGMENTS_REPO_ID, data_frames, tiny_run_config

from lerobot_dagger import schema
from lerobot_dagger.config import TrainingViewConfig, TrainSettings
from lerobot_dagger.errors import CheckpointNotFoundError, ConfigError
from lerobot_dagger.loop import read_progress, run
from lerobot_dagger.policies.act_residual.configuration_act_residual import ACTResidualConfig
from lerobot_dagger.policies.act_residual.modeling_act_residual import ACTResidualPolicy
from lerobot_dagger.policies.residual.base_checkpoint import BaseCheckpointChangedError, file_hashes
from lerobot_dagger.policies.residual.modeling_residual import residual_targets
from lerobot_dagger.strategies import CRDAggerConfig, HGDAggerConfig
from lerobot_dagger.training import train_policy
from lerobot_dagger.training_view import frame_weights


@pytest.fixture(scope="module")
def residual_run(tmp_path_factory) -> Path:
    """A tiny loop run with `--train.mode=residual`: round 0 trains an ACT base, round 1 (CR-DAgger's bounded pushes
    on the executing base) a residual head on it."""
    cfg = tiny_run_config(tmp_path_factory.mktemp("res") / "run", strategy=CRDAggerConfig(threshold=0.05, window=1,
                                                                                         release_threshold=0.02))
    cfg.scene.effort = True  # the head also sees the actuator forces
    cfg.train.mode = "residual"
    cfg.train.residual = ACTResidualConfig(hidden_dims=[16, 16], use_effort=True, device="cpu", push_to_hub=False)
    return run(cfg)


def _checkpoints(out: Path) -> tuple[Path, Path]:
    ckpts = read_progress(out)["checkpoints"]
    return Path(ckpts["0"]), Path(ckpts["1"])


def _obs(frame: pd.Series) -> dict[str, torch.Tensor]:
    keys = ("observation.state", "observation.environment_state", "observation.effort")
    return {k: torch.tensor(np.asarray(frame[k], dtype=np.float32))[None] for k in keys}


def test_the_types_register_with_lerobot():
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    for name in ("act_residual", "diffusion_residual"):
        assert PreTrainedConfig.get_choice_class(name).__name__.endswith("ResidualConfig")
        assert get_policy_class(name).name == name


def test_residual_rounds_train_a_head_on_the_frozen_round0_base(residual_run):
    base, residual = _checkpoints(residual_run)
    config = json.loads((residual / "config.json").read_text())
    assert config["type"] == "act_residual" and Path(config["base_path"]) == base
    assert config["base_files"] == file_hashes(base)  # the base on disk is the one the head was trained on
    policy = ACTResidualPolicy.from_pretrained(residual)
    # only the head is saved, with the effort input's normalization (the base never saw effort)
    assert {k.split(".")[0] for k in policy.state_dict()} == {"head", "effort_mean", "effort_std"}
    stats = json.loads((residual_run / "dataset/meta/stats.json").read_text())["observation.effort"]
    np.testing.assert_allclose(policy.effort_mean.numpy(), stats["mean"], rtol=1e-5)
    assert policy.head[0].in_features == 14 + 7 + 14 + 5 * 14  # state, cube pose, effort, the base's 5 actions
    assert not any(p.requires_grad for p in policy.base.parameters())
    saved = ACTResidualPolicy.from_pretrained(residual)  # a second load predicts the same
    frame = data_frames(residual_run / "dataset").iloc[0]
    torch.testing.assert_close(policy.predict_action_chunk(_obs(frame)), saved.predict_action_chunk(_obs(frame)))
    rows = [json.loads(line) for line in (residual_run / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1] and rows[1]["train_steps"] == 3  # round_steps


def test_cr_dagger_rounds_record_bounded_pushes_on_the_executing_base(residual_run):
    """Round 1's corrected frames: executed = action = the base's proposal + a push within the bounds, the expert's
    full label kept apart; no frame is under the expert's control."""
    frames = data_frames(residual_run / "dataset")
    round1 = frames[frames.dagger_round == 1]
    source = round1[schema.CONTROL_SOURCE].to_numpy().reshape(-1)
    corrected = source == int(schema.ControlSource.CORRECTED)
    assert corrected.any() and set(source[~corrected]) <= {int(schema.ControlSource.POLICY)}
    stack = {k: np.stack(round1[k].to_numpy())[corrected] for k in
             (schema.ACTION, schema.EXECUTED_ACTION, schema.POLICY_ACTION, schema.EXPERT_ACTION)}
    np.testing.assert_array_equal(stack[schema.ACTION], stack[schema.EXECUTED_ACTION])
    push = stack[schema.ACTION] - stack[schema.POLICY_ACTION]
    bound = CRDAggerConfig().push_bound()
    assert np.all(np.abs(push) <= bound + 1e-6)
    wanted = stack[schema.EXPERT_ACTION] - stack[schema.POLICY_ACTION]
    np.testing.assert_allclose(push, np.clip(wanted, -bound, bound), atol=1e-6)
    assert np.any(np.abs(wanted) > bound)  # an untrained base is far off: the bound did cut
    flags = {k: np.stack(round1[k].to_numpy()).reshape(-1) for k in (schema.INTERVENTION, schema.EXPERT_LABELED)}
    assert np.array_equal(flags[schema.INTERVENTION], corrected)
    assert np.array_equal(flags[schema.EXPERT_LABELED], corrected)


def test_training_leaves_the_base_bit_identical(residual_run, tmp_path):
    base, _ = _checkpoints(residual_run)
    before = file_hashes(base)
    cfg = ACTResidualConfig(base_path=str(base), hidden_dims=[8], device="cpu", push_to_hub=False)
    policy = ACTResidualPolicy(cfg)
    weights = {k: v.clone() for k, v in policy.base.state_dict().items()}
    result = train_policy(residual_run / "dataset", repo_id="local/run", policy=cfg, output_dir=tmp_path / "t",
                          settings=TrainSettings(steps=3, batch_size=8, view=TrainingViewConfig(mode="all_weighted")))
    trained = ACTResidualPolicy.from_pretrained(result.checkpoint_dir)
    assert all(torch.equal(weights[k], v) for k, v in trained.base.state_dict().items())
    assert file_hashes(base) == before
    assert any(p.abs().sum() > 0 for p in trained.head[-1].parameters())  # the zero-initialised output layer moved


def test_zero_init_composite_equals_the_base_and_base_actions_agree_with_the_recorded_proposal(residual_run):
    """A fresh head adds nothing; the base chunk recomputed from a frame equals the `policy_action` the base
    proposed while collecting round 1 at the first frame of each episode (a fresh chunk there)."""
    base, _ = _checkpoints(residual_run)
    policy = ACTResidualPolicy(ACTResidualConfig(base_path=str(base), hidden_dims=[8], device="cpu"))
    frames = data_frames(residual_run / "dataset")
    firsts = frames[(frames.dagger_round == 1) & (frames.frame_index == 0)]
    assert len(firsts) == 2
    for _, frame in firsts.iterrows():
        chunk, _ = policy.base_chunk(_obs(frame))
        np.testing.assert_allclose(chunk[0, 0].numpy(), np.asarray(frame["policy_action"]), atol=1e-5)
        torch.testing.assert_close(policy.predict_action_chunk(_obs(frame)), chunk[:, : policy.config.horizon])


def test_a_head_on_some_dimensions_keeps_the_base_action_on_the_others(residual_run):
    """`corrected_dims`: outside them the composite is the base exactly and the loss counts nothing, whatever the
    head's weights or the labels say; inside them the head acts as without the option."""
    base, _ = _checkpoints(residual_run)
    arms = list(schema.ARM_JOINT_DIMS)
    masked = ACTResidualPolicy(ACTResidualConfig(base_path=str(base), hidden_dims=[8], corrected_dims=arms,
                                                 device="cpu"))
    full = ACTResidualPolicy(ACTResidualConfig(base_path=str(base), hidden_dims=[8], device="cpu"))
    torch.manual_seed(0)
    for p in masked.head.parameters():
        torch.nn.init.normal_(p, std=0.5)
    full.head.load_state_dict(masked.head.state_dict())
    frame = data_frames(residual_run / "dataset").iloc[7]
    chunk, _ = masked.base_chunk(_obs(frame))
    composite, unmasked = masked.predict_action_chunk(_obs(frame)), full.predict_action_chunk(_obs(frame))
    grippers = list(schema.GRIPPER_DIMS)
    assert torch.equal(composite[..., grippers], chunk[..., grippers])
    torch.testing.assert_close(composite[..., arms], unmasked[..., arms])
    assert (composite[..., arms] - chunk[..., arms]).abs().min() > 0
    # a label off on the grippers only: no loss there, however far off
    batch = {k: v.expand(2, -1) for k, v in _obs(frame).items()}
    masked.eval()
    with torch.no_grad():
        pred = masked.predict_action_chunk(batch)
    far = pred.clone()
    far[..., grippers] += 5.0
    for label in (pred, far):
        loss, _ = masked.forward({**batch, "action": label, schema.INTERVENTION: torch.ones(2, 1, dtype=torch.bool)})
        assert loss.item() == pytest.approx(masked.config.l2_weight * float(
            (((pred - chunk) / masked.action_std) ** 2).sum() / (2 * masked.config.horizon * len(arms))), rel=1e-4)
    with pytest.raises(ConfigError, match=r"corrected_dims=\[3, 14\] is invalid: \[14\] outside the base's 14"):
        ACTResidualPolicy(ACTResidualConfig(base_path=str(base), corrected_dims=[3, 14], device="cpu"))
    with pytest.raises(ConfigError, match=r"corrected_dims=\[2, 2\] is invalid; expected a non-empty list"):
        ACTResidualConfig(corrected_dims=[2, 2], device="cpu")


def test_targets_are_zero_where_nothing_was_corrected():
    action, base = torch.randn(4, 5, 14), torch.randn(4, 5, 14)
    corrected = torch.tensor([[True], [False], [True], [False]])
    target = residual_targets(action, base, corrected)
    assert torch.equal(target[[1, 3]], torch.zeros(2, 5, 14))
    torch.testing.assert_close(target[[0, 2]], (action - base)[[0, 2]])
    torch.testing.assert_close(residual_targets(action, base, None), action - base)


def test_onset_windows_are_oversampled_over_every_frame():
    intervention = np.zeros(40, dtype=bool)
    intervention[[0, 1, 12, 13, 14, 30]] = True  # frame 0 is no onset; onsets at 12 and 30
    w = frame_weights(TrainingViewConfig(mode="all_weighted", onset_weight=4.0, onset_window=10),
                      expert_labeled=None, intervention=intervention, dagger_round=None,
                      ep_start=np.zeros(40, dtype=np.int64), ep_end=np.full(40, 40, dtype=np.int64))
    expected = np.ones(40)
    expected[12:22] = expected[30:40] = 4.0
    np.testing.assert_array_equal(w, expected)


def test_bad_bases_and_settings_are_refused(residual_run, tmp_path):
    base, residual = _checkpoints(residual_run)
    with pytest.raises(ConfigError, match="base_path=None is invalid"):
        ACTResidualPolicy(ACTResidualConfig(device="cpu"))
    with pytest.raises(CheckpointNotFoundError, match="holds no policy checkpoint"):
        ACTResidualPolicy(ACTResidualConfig(base_path=str(tmp_path), device="cpu"))
    with pytest.raises(ConfigError, match="holds a 'act_residual' policy; expected a 'act' checkpoint"):
        ACTResidualPolicy(ACTResidualConfig(base_path=str(residual), device="cpu"))
    with pytest.raises(ConfigError, match="n_action_steps=6 is invalid; expected an integer in \\[1, horizon=5\\]"):
        ACTResidualConfig(n_action_steps=6, device="cpu")
    with pytest.raises(ConfigError, match="use_effort=True needs 'observation.effort' among the inputs"):
        ACTResidualPolicy(ACTResidualConfig(base_path=str(base), use_effort=True, device="cpu"))
    with pytest.raises(ConfigError, match="horizon=9 is invalid; the base predicts 5 actions"):
        ACTResidualPolicy(ACTResidualConfig(base_path=str(base), horizon=9, n_action_steps=9, device="cpu"))
    # a residual whose base changed after training: the error names the file
    moved = tmp_path / "base"
    shutil.copytree(base, moved)
    config = json.loads((residual / "config.json").read_text())
    config["base_path"] = str(moved)
    copy = tmp_path / "residual"
    shutil.copytree(residual, copy)
    (copy / "config.json").write_text(json.dumps(config))
    ACTResidualPolicy.from_pretrained(copy)  # an identical copy of the base is accepted
    with (moved / "model.safetensors").open("ab") as f:
        f.write(b"\0")
    with pytest.raises(BaseCheckpointChangedError, match=r"model\.safetensors \(changed\)"):
        ACTResidualPolicy.from_pretrained(copy)


def test_residual_mode_refuses_a_mismatched_head_type(tmp_path):
    from lerobot_dagger.policies.diffusion_residual.configuration_diffusion_residual import DiffusionResidualConfig

    cfg = tiny_run_config(tmp_path / "x", strategy=HGDAggerConfig())
    cfg.train.mode = "residual"
    cfg.train.residual = DiffusionResidualConfig(device="cpu")
    with pytest.raises(ConfigError, match="train.residual.type='diffusion_residual' is invalid for policy.type='act'"):
        cfg.validate()
    cfg.train.residual = ACTResidualConfig(corrected_dims=[0, 14], device="cpu")
    with pytest.raises(ConfigError, match=r"train.residual.corrected_dims=\[0, 14\] is invalid; expected indices"):
        cfg.validate()  # at the start of the run, not at round 1's training


def test_a_residual_on_a_diffusion_base(dataset_root, tmp_path):
    pytest.importorskip("diffusers")
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_dagger.policies.diffusion_residual.configuration_diffusion_residual import DiffusionResidualConfig
    from lerobot_dagger.policies.diffusion_residual.modeling_diffusion_residual import DiffusionResidualPolicy

    base_cfg = DiffusionConfig(n_obs_steps=2, horizon=8, n_action_steps=6, drop_n_last_frames=3, down_dims=(16, 32),
                               kernel_size=3, n_groups=4, diffusion_step_embed_dim=16, num_train_timesteps=10,
                               pretrained_backbone_weights=None, device="cpu", push_to_hub=False)
    base = train_policy(dataset_root, repo_id=SEGMENTS_REPO_ID, policy=base_cfg, output_dir=tmp_path / "base",
                        settings=TrainSettings(steps=2, batch_size=8)).checkpoint_dir
    cfg = DiffusionResidualConfig(base_path=str(base), hidden_dims=[8], device="cpu", push_to_hub=False)
    assert cfg.observation_delta_indices == [-1, 0]  # the base's observation window
    result = train_policy(dataset_root, repo_id=SEGMENTS_REPO_ID, policy=cfg, output_dir=tmp_path / "res",
                          settings=TrainSettings(steps=2, batch_size=8))
    assert np.isfinite(result.final_loss)
    policy = DiffusionResidualPolicy.from_pretrained(result.checkpoint_dir)
    obs = {"observation.state": torch.zeros(1, 14), "observation.environment_state": torch.zeros(1, 7)}
    actions = [policy.select_action(dict(obs)) for _ in range(7)]  # a new composite chunk after 5 steps
    assert all(a.shape == (1, 14) and torch.isfinite(a).all() for a in actions)


def test_the_heads_functional_forward_equals_its_modules_in_sequence():
    """`ResidualMLP` skips the modules' call overhead (and eval-mode dropout), not their function."""
    from lerobot_dagger.policies.residual.modeling_residual import residual_mlp

    head = residual_mlp(12, [16, 16], 10, dropout=0.1)
    for layer in head:  # a non-zero output layer, so the comparison sees every layer
        if isinstance(layer, torch.nn.Linear):
            torch.nn.init.normal_(layer.weight)
    x = torch.randn(4, 12)
    as_modules = torch.nn.Sequential(*head)
    for training in (False, True):
        head.train(training)
        torch.manual_seed(0)
        ours = head(x)
        torch.manual_seed(0)
        torch.testing.assert_close(ours, as_modules(x))
    head.eval()
    torch.testing.assert_close(head(x[0]), as_modules(x[0]))  # an unbatched input takes the linear path
