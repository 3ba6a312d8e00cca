"""Tests of `lerobot_dagger.training`: the dataset view, the sampler weights, and real runs of LeRobot's trainer.

The datasets are real LeRobotDataset v3 folders written with `LeRobotDataset.create` from short rollouts of the
transfer-cube scene under a smooth action, with synthetic label patterns (demos, corrections shorter and longer
than the chunk, a β-style expert label without intervention). Policies are tiny and trained for a few steps.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_dagger.errors import CheckpointNotFoundError, ConfigError, DatasetMismatchError, DatasetNotFoundError
from lerobot_dagger.schema import dagger_features, observation_features
from lerobot_dagger.training import (
    TrainingView,
    TrainingViewConfig,
    WeightedFrameSampler,
    _trainer_hooks,
    episodes_for_rounds,
    train_policy,
)

REPO_ID = "local/dagger_test"
CHUNK = 5
#: (length, round, labelled segments [start, end), intervention segments [start, end)) per episode.
EPISODES = [
    (40, 0, [(0, 40)], [(0, 40)]),  # demo: all expert, all in control (frame 0 is no onset)
    (30, 1, [(10, 13), (20, 28)], [(10, 13), (20, 28)]),  # a 3-frame correction (< chunk) and an 8-frame one
    (50, 2, [(5, 7), (15, 18), (30, 45)], [(5, 7), (30, 45)]),  # (15, 18): labelled, expert not in control
]
EXPERT_OFFSET = 0.25  # expert actions = policy action + this, so labels and autonomous actions differ


def _in(segments, t):
    return any(a <= t < b for a, b in segments)


def _policy_action(q0: np.ndarray, t: int) -> np.ndarray:
    return (q0 + 0.1 * np.sin(t / 10.0 + np.arange(14) / 3.0)).astype(np.float32)


def _write_dataset(root: Path, episodes=EPISODES, cameras: dict | None = None) -> Path:
    from lerobot.datasets import LeRobotDataset

    from lerobot_dagger.envs import make_env

    features = observation_features(7, cameras, use_videos=False) | dagger_features()
    ds = LeRobotDataset.create(repo_id=REPO_ID, root=root, fps=50, features=features, robot_type="aloha", use_videos=False)
    env = make_env("transfer_cube", obs_type="state")
    rng = np.random.default_rng(0)
    for ep, (length, rnd, labelled, intervention) in enumerate(episodes):
        obs, _ = env.reset(seed=ep)
        q0 = obs["agent_pos"].astype(np.float32)
        for t in range(length):
            pol = _policy_action(q0, t)
            exp = pol + EXPERT_OFFSET
            lab, itv = _in(labelled, t), _in(intervention, t)
            executed = exp if itv else pol
            frame = {
                "observation.state": obs["agent_pos"].astype(np.float32),
                "observation.environment_state": obs["environment_state"].astype(np.float32),
                "action": exp if lab else executed,
                "intervention": np.array([itv]),
                "control_source": np.array([1 if itv else 0], dtype=np.int64),
                "expert_labeled": np.array([lab]),
                "policy_action": pol,
                "expert_action": exp if lab else np.full(14, np.nan, np.float32),
                "executed_action": executed,
                "gate_score": np.array([np.nan], np.float32),
                "segment": np.array([2 if itv else 0], dtype=np.int64),
                "dagger_round": np.array([rnd], dtype=np.int64),
                "task": "Transfer the cube",
            }
            for cam, (h, w) in (cameras or {}).items():
                frame[f"observation.images.{cam}"] = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
            ds.add_frame(frame)
            obs, *_ = env.step(executed)
        ds.save_episode()
    ds.finalize()
    env.close()
    return root


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    return _write_dataset(tmp_path_factory.mktemp("ds") / "dagger")


def _tiny_act(**overrides):
    from lerobot.policies.act.configuration_act import ACTConfig

    kw = dict(
        dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1, n_decoder_layers=1, n_vae_encoder_layers=1,
        latent_dim=8, chunk_size=CHUNK, n_action_steps=CHUNK, pretrained_backbone_weights=None, device="cpu",
        push_to_hub=False,
    )
    return ACTConfig(**(kw | overrides))


def _stock(root, episodes=None, action_deltas=range(CHUNK), obs_deltas=None):
    """The stock dataset as LeRobot's trainer builds it, with windows on `action` and (optionally) every obs key."""
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata

    dt = {"action": [d / 50 for d in action_deltas]}
    if obs_deltas is not None:
        obs_keys = [k for k in LeRobotDatasetMetadata(REPO_ID, root=root).features if k.startswith("observation.")]
        dt |= {k: [d / 50 for d in obs_deltas] for k in obs_keys}
    return LeRobotDataset(REPO_ID, root=root, episodes=episodes, delta_timestamps=dt, return_uint8=True)


def _features(dataset) -> tuple[dict, dict]:
    """(input_features, output_features) of a policy trained on `dataset`, as LeRobot's `make_policy` sets them."""
    from lerobot.configs.types import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    features = dataset_to_policy_features(dataset.meta.features)
    outputs = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    return {k: f for k, f in features.items() if k not in outputs}, outputs


def _assert_items_equal(a: dict, b: dict, where: str) -> None:
    assert a.keys() == b.keys(), f"{where}: keys differ: {a.keys() ^ b.keys()}"
    for k in a:
        if isinstance(a[k], str):
            assert a[k] == b[k], f"{where}: {k}"
            continue
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, f"{where}: {k} {a[k].dtype}{tuple(a[k].shape)} vs {b[k].dtype}{tuple(b[k].shape)}"
        assert torch.equal(a[k].nan_to_num(7.0), b[k].nan_to_num(7.0)), f"{where}: {k} values differ"


# ---------------------------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, bad",
    [
        ({"mode": "expert"}, "'expert'"),
        ({"onset_weight": 0.0}, "0.0"),
        ({"onset_weight": float("nan")}, "nan"),
        ({"onset_window": 0}, "onset_window=0"),
        ({"mode": "weighted", "recency_decay": 1.5}, "1.5"),
        ({"mode": "labels", "recency_decay": 0.5}, "0.5"),  # recency only applies to "weighted"
    ],
)
def test_config_rejects_bad_values(kwargs, bad):
    with pytest.raises(ConfigError, match=bad):
        TrainingViewConfig(**kwargs)


# ---------------------------------------------------------------------------------------------------------------
# The view against the stock dataset
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "episodes, action_deltas, obs_deltas",
    [
        (None, range(CHUNK), None),  # ACT: action chunk only
        ([1, 2], range(CHUNK), None),  # episode-filtered (rows ≠ absolute indices)
        ([0, 2], range(-1, 7), [-1, 0]),  # Diffusion-like: action and observation windows reaching back
    ],
)
def test_view_items_equal_stock_items_in_all_mode(dataset_root, episodes, action_deltas, obs_deltas):
    stock = _stock(dataset_root, episodes, action_deltas, obs_deltas)
    view = TrainingView(stock, TrainingViewConfig(mode="all"))
    assert len(view) == len(stock) and view.num_frames == stock.num_frames and view.meta is stock.meta
    for i in range(len(stock)):
        _assert_items_equal(stock[i], view[i], f"item {i}")
    # DataLoader workers (spawn) receive the view pickled.
    clone = pickle.loads(pickle.dumps(view))
    _assert_items_equal(view[len(view) - 1], clone[len(view) - 1], "unpickled view")


def test_view_items_equal_stock_items_with_images(tmp_path):
    root = _write_dataset(tmp_path / "img", [(12, 0, [(0, 12)], []), (9, 1, [(2, 5)], [(2, 5)])], cameras={"top": (8, 12)})
    stock = _stock(root, None, range(3), [-1, 0])
    view = TrainingView(stock, TrainingViewConfig(mode="all"))
    for i in range(len(stock)):
        _assert_items_equal(stock[i], view[i], f"item {i}")


def test_labels_mode_pads_exactly_past_a_short_correction(dataset_root):
    stock = _stock(dataset_root)
    view = TrainingView(stock, TrainingViewConfig(mode="labels"))
    off = 40  # episode 1 starts at row 40; its 3-frame correction is rows 50..52, autonomous from 53
    expected = {
        off + 10: [0, 0, 0, 1, 1],
        off + 11: [0, 0, 1, 1, 1],
        off + 12: [0, 1, 1, 1, 1],
        off + 20: [0, 0, 0, 0, 0],  # 8-frame correction: whole chunk inside
        off + 24: [0, 0, 0, 0, 1],
        off + 27: [0, 1, 1, 1, 1],
        off + 13: [1, 1, 1, 1, 1],  # autonomous frame: nothing to learn (and never sampled)
        39: [0, 1, 1, 1, 1],  # demo's last frame: episode end
    }
    for row, pad in expected.items():
        assert view[row]["action_is_pad"].int().tolist() == pad, f"row {row}"
        ep_end = 40 if row < 40 else 70
        assert stock[row]["action_is_pad"].int().tolist() == [int(row + k >= ep_end) for k in range(CHUNK)]
    # Masked targets hold the last label of the segment, not the autonomous actions that followed it.
    item, raw = view[off + 10], stock.hf_dataset
    last_label = raw[off + 12]["action"]
    autonomous = raw[off + 13]["action"]
    assert torch.equal(item["action"][3], last_label) and torch.equal(item["action"][4], last_label)
    assert not torch.allclose(item["action"][3], autonomous)
    assert torch.equal(stock[off + 10]["action"][3], autonomous)  # what "all" mode (stock) trains on
    # The β-style labels (15..17 in episode 2, no intervention) are a labelled run of their own.
    assert view[70 + 15]["action_is_pad"].int().tolist() == [0, 0, 0, 1, 1]


def test_act_loss_ignores_masked_targets(dataset_root):
    """The mask must reach ACT's own L1: changing a masked target leaves the loss unchanged, a valid one not."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.modeling_act import ACTPolicy

    stock = _stock(dataset_root)
    view = TrainingView(stock, TrainingViewConfig(mode="labels"))
    cfg = _tiny_act()
    cfg.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (14,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (7,)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (14,))}
    torch.manual_seed(0)
    policy = ACTPolicy(cfg).eval()  # eval: no dropout, no VAE sampling → deterministic L1
    batch = torch.utils.data.default_collate([view[50], view[51]])
    base_loss, _ = policy.forward(batch)
    masked = {**batch, "action": batch["action"].clone()}
    masked["action"][0, 3:] += 100.0  # row 50: targets 3, 4 are past the correction
    assert torch.allclose(policy.forward(masked)[0], base_loss)
    valid = {**batch, "action": batch["action"].clone()}
    valid["action"][0, 2] += 100.0
    assert not torch.allclose(policy.forward(valid)[0], base_loss)


# ---------------------------------------------------------------------------------------------------------------
# Sampler weights
# ---------------------------------------------------------------------------------------------------------------
def test_sampler_weights_labels_and_onset_window(dataset_root):
    stock = _stock(dataset_root)
    labelled = np.asarray(stock.hf_dataset.with_format("numpy")["expert_labeled"]).reshape(-1).astype(bool)

    w_all = TrainingView(stock, TrainingViewConfig(mode="all")).frame_weights()
    assert np.all(w_all == 1.0)

    w_lab = TrainingView(stock, TrainingViewConfig(mode="labels")).frame_weights()
    assert np.array_equal(w_lab > 0, labelled) and set(np.unique(w_lab)) == {0.0, 1.0}

    w = TrainingView(stock, TrainingViewConfig(mode="weighted", onset_weight=4.0, onset_window=10)).frame_weights()
    assert np.all(w[~labelled] == 0)
    assert np.all(w[0:40] == 1.0)  # demo: no onset (frame 0 is not a correction onset)
    # Episode 1 (rows 40..69): onsets at 50 and 60; the window is 10 frames but only labelled frames weigh.
    assert np.all(w[50:53] == 4.0) and np.all(w[60:68] == 4.0)
    # Episode 2 (rows 70..119): onsets at 75 and 100; window 100..109 ×4, 110..114 ×1; 85..87 labelled, no onset.
    assert np.all(w[75:77] == 4.0) and np.all(w[85:88] == 1.0)
    assert np.all(w[100:110] == 4.0) and np.all(w[110:115] == 1.0)

    w_rec = TrainingView(stock, TrainingViewConfig(mode="weighted", recency_decay=0.5)).frame_weights()
    assert w_rec[10] == 0.25 and w_rec[50] == 4.0 * 0.5 and w_rec[85] == 1.0 and w_rec[100] == 4.0

    w_drop = TrainingView(stock, TrainingViewConfig(mode="all")).frame_weights(drop_n_last_frames=7)
    assert np.all(w_drop[33:40] == 0) and w_drop[32] == 1 and np.all(w_drop[113:120] == 0)


def test_weighted_sampler_is_deterministic_resumable_and_proportional():
    w = np.zeros(40)
    w[:10], w[10:20] = 4.0, 1.0  # frames 20.. are never drawn
    s = WeightedFrameSampler(w, seed=3)
    assert len(s) == 20
    e0, e1 = list(s), list(s)  # each __iter__ is one epoch
    assert e0 == list(WeightedFrameSampler(w, seed=3)) and e0 != e1 and max(e0 + e1) < 20
    # Resume: the trainer loads {"epoch", "start_index"} and expects the rest of that epoch.
    r = WeightedFrameSampler(w, seed=3)
    r.load_state_dict({"epoch": 1, "start_index": 5})
    assert list(r) == e1[5:]
    counts = np.bincount(np.concatenate([s.epoch_order(e).numpy() for e in range(300)]), minlength=40)
    assert 3.4 < counts[:10].sum() / counts[10:20].sum() < 4.6
    # Equal weights: a permutation of the positive frames (no repeats), as LeRobot's sampler.
    u = list(WeightedFrameSampler(np.r_[np.ones(8), np.zeros(4)], seed=0))
    assert sorted(u) == list(range(8))
    with pytest.raises(ConfigError):
        WeightedFrameSampler(np.zeros(5))


def test_round_selection(dataset_root):
    assert episodes_for_rounds(dataset_root, None) is None
    assert episodes_for_rounds(dataset_root, [1, 2]) == [1, 2]
    assert episodes_for_rounds(dataset_root, [0]) == [0]
    with pytest.raises(ConfigError, match=r"rounds present: \[0, 1, 2\]"):
        episodes_for_rounds(dataset_root, [7])


def test_hooks_are_restored_even_on_error():
    import lerobot.scripts.lerobot_train as lt

    before = (lt.make_train_eval_datasets, lt.EpisodeAwareSampler, lt.update_policy)
    with pytest.raises(KeyError):
        with _trainer_hooks(TrainingViewConfig()):
            assert lt.EpisodeAwareSampler is not before[1]
            raise KeyError("boom")
    assert (lt.make_train_eval_datasets, lt.EpisodeAwareSampler, lt.update_policy) == before


# ---------------------------------------------------------------------------------------------------------------
# Real runs of LeRobot's trainer
# ---------------------------------------------------------------------------------------------------------------
def test_train_act_checkpoint_warm_start_and_errors(dataset_root, tmp_path):
    from lerobot.policies.act.modeling_act import ACTPolicy
    from safetensors.torch import load_file

    import lerobot.scripts.lerobot_train as lt

    names = (lt.make_train_eval_datasets, lt.EpisodeAwareSampler, lt.update_policy)
    view = TrainingViewConfig(mode="weighted", recency_decay=0.8)
    r1 = train_policy(dataset_root, repo_id=REPO_ID, policy=_tiny_act(), output_dir=tmp_path / "r1", steps=3,
                      batch_size=8, rounds=[1, 2], view=view, log_freq=1)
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
    r2 = train_policy(dataset_root, repo_id=REPO_ID, policy=_tiny_act(optimizer_lr=1e-12), output_dir=tmp_path / "r2",
                      steps=2, batch_size=8, view=TrainingViewConfig(mode="labels"), init_from=tmp_path / "r1")
    w1, w2 = load_file(r1.checkpoint_dir / "model.safetensors"), load_file(r2.checkpoint_dir / "model.safetensors")
    assert w1.keys() == w2.keys() and all(torch.allclose(w1[k], w2[k], atol=1e-8) for k in w1)
    r3 = train_policy(dataset_root, repo_id=REPO_ID, policy=_tiny_act(optimizer_lr=1e-12), output_dir=tmp_path / "r3",
                      steps=1, batch_size=8, seed=1)  # from scratch: other weights
    w3 = load_file(r3.checkpoint_dir / "model.safetensors")
    assert not all(torch.allclose(w1[k], w3[k], atol=1e-4) for k in w1)

    kw = dict(repo_id=REPO_ID, policy=_tiny_act(), steps=1, batch_size=4)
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
        train_policy(dataset_root, output_dir=tmp_path / "x4", init_from=r1.checkpoint_dir,
                     **(kw | {"policy": DiffusionConfig(device="cpu", push_to_hub=False)}))


def test_train_diffusion_tiny(dataset_root, tmp_path):
    pytest.importorskip("diffusers")
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    cfg = DiffusionConfig(
        n_obs_steps=2, horizon=8, n_action_steps=4, drop_n_last_frames=3, down_dims=(16, 32), kernel_size=3,
        n_groups=4, diffusion_step_embed_dim=16, num_train_timesteps=10, do_mask_loss_for_padding=True,
        pretrained_backbone_weights=None, device="cpu", push_to_hub=False,
    )
    r = train_policy(dataset_root, repo_id=REPO_ID, policy=cfg, output_dir=tmp_path / "diff", steps=2, batch_size=8,
                     view=TrainingViewConfig(mode="labels"))
    assert r.steps == 2 and np.isfinite(r.final_loss)
    policy = DiffusionPolicy.from_pretrained(r.checkpoint_dir)
    assert policy.config.horizon == 8 and policy.config.down_dims == (16, 32)


def test_cli_train(dataset_root, tmp_path, capsys):
    from lerobot_dagger import cli

    out = tmp_path / "cli_run"
    rc = cli.main([
        "train", f"--dataset_root={dataset_root}", f"--output_dir={out}", f"--repo_id={REPO_ID}",
        "--policy.type=act", "--policy.dim_model=32", "--policy.n_heads=2", "--policy.dim_feedforward=64",
        "--policy.n_encoder_layers=1", "--policy.n_vae_encoder_layers=1", f"--policy.chunk_size={CHUNK}",
        f"--policy.n_action_steps={CHUNK}", "--policy.device=cpu", "--policy.pretrained_backbone_weights=null",
        "--rounds=[2]", "--view.mode=weighted", "--view.onset_window=5", "--steps=2", "--batch_size=4",
        "--scheduler.type=cosine_decay_with_warmup", "--scheduler.num_warmup_steps=0", "--scheduler.num_decay_steps=2",
        "--scheduler.peak_lr=1e-3", "--scheduler.decay_lr=1e-5",
    ])
    assert rc == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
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
    ds = LeRobotDataset.create(repo_id=REPO_ID, root=tmp_path / "plain", fps=50, features=features, robot_type="aloha",
                               use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(8):
        ds.add_frame({"observation.state": rng.normal(size=14).astype(np.float32),
                      "observation.environment_state": rng.normal(size=7).astype(np.float32),
                      "action": rng.normal(size=14).astype(np.float32), "task": "t"})
    ds.save_episode()
    ds.finalize()
    stock = _stock(tmp_path / "plain")
    assert TrainingView(stock, TrainingViewConfig(mode="all")).frame_weights().sum() == 8
    with pytest.raises(DatasetMismatchError, match="expert_labeled"):
        TrainingView(stock, TrainingViewConfig(mode="labels"))
    with pytest.raises(DatasetMismatchError, match="dagger_round"):
        episodes_for_rounds(tmp_path / "plain", [0])


# ---------------------------------------------------------------------------------------------------------------
# Relative actions
# ---------------------------------------------------------------------------------------------------------------
def test_relative_actions_train_on_chunks_relative_to_their_first_state(dataset_root):
    """The view keeps the items and swaps the action stats; the inserted LeRobot step converts each chunk."""
    from lerobot.processor import NormalizerProcessorStep, RelativeActionsProcessorStep

    from lerobot_dagger.relative_actions import add_relative_steps, relative_mask
    from lerobot_dagger.schema import MOTOR_NAMES

    mask = relative_mask(MOTOR_NAMES)
    assert [n for n, m in zip(MOTOR_NAMES, mask) if not m] == ["left_gripper", "right_gripper"]
    stock = _stock(dataset_root)
    absolute = TrainingView(stock, TrainingViewConfig(mode="labels"))
    view = TrainingView(stock, TrainingViewConfig(mode="labels"), relative_actions=True)
    for i in (0, 45, 52, 100):
        _assert_items_equal(absolute[i], view[i], f"frame {i}")
    # Stats of every full in-episode chunk relative to its first state (not the base's absolute stats).
    actions = stock.hf_dataset.with_format("numpy")["action"]
    states = stock.hf_dataset.with_format("numpy")["observation.state"]
    rel = []
    start = 0
    for length, *_ in EPISODES:
        for t in range(start, start + length - CHUNK + 1):
            rel.append(actions[t : t + CHUNK] - states[t] * mask)
        start += length
    rel = np.concatenate(rel)
    assert np.allclose(view.meta.stats["action"]["mean"], rel.mean(0), atol=1e-5)
    assert np.allclose(view.meta.stats["action"]["std"], rel.std(0), atol=1e-4)
    assert not np.allclose(stock.meta.stats["action"]["mean"], view.meta.stats["action"]["mean"])
    assert view.meta.stats["observation.state"] is stock.meta.stats["observation.state"]

    # The pair goes around the normalizer; the relative step turns a (B, T, D) chunk into chunk - state[t].
    from lerobot.policies.factory import make_pre_post_processors

    config = _tiny_act()
    config.input_features, config.output_features = _features(stock)
    pre, post = make_pre_post_processors(config, dataset_stats=view.meta.stats)
    add_relative_steps(pre, post, MOTOR_NAMES)
    add_relative_steps(pre, post, MOTOR_NAMES)  # idempotent
    kinds = [type(s) for s in pre.steps]
    assert kinds.count(RelativeActionsProcessorStep) == 1
    assert kinds.index(RelativeActionsProcessorStep) + 1 == kinds.index(NormalizerProcessorStep)
    batch = torch.utils.data.default_collate([absolute[i] for i in (3, 60)])
    out = pre(dict(batch))
    expected = batch["action"] - batch["observation.state"][:, None, :] * torch.from_numpy(mask)
    mean, std = (torch.as_tensor(view.meta.stats["action"][k], dtype=torch.float32) for k in ("mean", "std"))
    assert torch.allclose(out["action"], (expected - mean) / (std + 1e-8), atol=1e-4)
    # ... and the postprocessor adds the cached state back to a whole chunk.
    back = post(out["action"])
    assert torch.allclose(back, batch["action"], atol=1e-4)


def test_relative_checkpoint_anchors_each_chunk_at_its_first_state(dataset_root, tmp_path):
    """The saved processors add the state back on the arm joints only, a chunk at a time; warm starts keep it."""
    from lerobot_dagger.collect import PolicyRunner
    from lerobot_dagger.envs import make_env
    from lerobot_dagger.relative_actions import checkpoint_uses_relative_actions, relative_mask
    from lerobot_dagger.schema import MOTOR_NAMES

    r1 = train_policy(dataset_root, repo_id=REPO_ID, policy=_tiny_act(n_action_steps=3), output_dir=tmp_path / "rel",
                      steps=3, batch_size=8, relative_actions=True)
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
    r2 = train_policy(dataset_root, repo_id=REPO_ID, policy=_tiny_act(n_action_steps=3), output_dir=tmp_path / "rel2",
                      steps=1, batch_size=8, relative_actions=True, init_from=r1.checkpoint_dir)
    pre = json.loads((r2.checkpoint_dir / "policy_preprocessor.json").read_text())["steps"]
    assert [s["registry_name"] for s in pre].count("relative_actions_processor") == 1
    with pytest.raises(ConfigError, match="relative_actions"):
        train_policy(dataset_root, repo_id=REPO_ID, policy=_tiny_act(), output_dir=tmp_path / "x", steps=1,
                     batch_size=8, init_from=r1.checkpoint_dir)
    absolute = train_policy(dataset_root, repo_id=REPO_ID, policy=_tiny_act(), output_dir=tmp_path / "abs", steps=1,
                            batch_size=8)
    assert not checkpoint_uses_relative_actions(absolute.checkpoint_dir)
    assert not PolicyRunner(absolute.checkpoint_dir).relative_chunks
    with pytest.raises(ConfigError, match="temporal_ensemble_coeff"):
        train_policy(dataset_root, repo_id=REPO_ID, policy=_tiny_act(n_action_steps=1, temporal_ensemble_coeff=0.01),
                     output_dir=tmp_path / "z", steps=1, batch_size=8, relative_actions=True)
    with pytest.raises(ConfigError, match="relative_actions"):
        train_policy(dataset_root, repo_id=REPO_ID, policy=_tiny_act(), output_dir=tmp_path / "y", steps=1,
                     batch_size=8, init_from=absolute.checkpoint_dir, relative_actions=True)
