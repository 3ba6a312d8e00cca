"""`training_view`: the dataset view against LeRobot's stock items, label masks, sampler weights, relative stats.

The datasets are real LeRobotDataset v3 folders (`fixtures.segments_dataset`): short transfer-cube rollouts under a
smooth action, with synthetic label patterns (demos, corrections shorter and longer than the chunk, a β-style
expert label without intervention).
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from fixtures import (
    CHUNK,
    SEGMENT_EPISODES,
    assert_items_equal,
    policy_features,
    segments_dataset,
    stock_dataset,
    tiny_training_act,
)

from lerobot_dagger.config import TrainingViewConfig
from lerobot_dagger.errors import ConfigError
from lerobot_dagger.training_view import TrainingView, WeightedFrameSampler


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
    stock = stock_dataset(dataset_root, episodes, action_deltas, obs_deltas)
    view = TrainingView(stock, TrainingViewConfig(mode="all"))
    assert len(view) == len(stock) and view.num_frames == stock.num_frames and view.meta is stock.meta
    for i in range(len(stock)):
        assert_items_equal(stock[i], view[i], f"item {i}")
    # DataLoader workers (spawn) receive the view pickled.
    clone = pickle.loads(pickle.dumps(view))
    assert_items_equal(view[len(view) - 1], clone[len(view) - 1], "unpickled view")


def test_view_items_equal_stock_items_with_images(tmp_path):
    root = segments_dataset(
        tmp_path / "img", [(12, 0, [(0, 12)], []), (9, 1, [(2, 5)], [(2, 5)])], cameras={"top": (8, 12)}
    )
    stock = stock_dataset(root, None, range(3), [-1, 0])
    view = TrainingView(stock, TrainingViewConfig(mode="all"))
    for i in range(len(stock)):
        assert_items_equal(stock[i], view[i], f"item {i}")


def test_labels_mode_pads_exactly_past_a_short_correction(dataset_root):
    stock = stock_dataset(dataset_root)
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
    # The β-style labels (15..17 in episode 2, the learner in control): each frame's own label only, since the
    # states after it were reached by the learner's actions, not by the expert's continuation.
    assert view[70 + 15]["action_is_pad"].int().tolist() == [0, 1, 1, 1, 1]


def test_chunk_targets_stop_after_the_first_learner_step(tmp_path):
    """β-mixing inside a labelled run (expert, learner, expert at 15, 16, 17): a frame's chunk keeps the labels up to
    and including the first state the learner's action led to."""
    root = segments_dataset(tmp_path / "beta", episodes=[(30, 1, [(15, 18)], [(15, 16), (17, 18)])])
    view = TrainingView(stock_dataset(root), TrainingViewConfig(mode="labels"))
    assert view[15]["action_is_pad"].int().tolist() == [0, 0, 1, 1, 1]
    assert view[16]["action_is_pad"].int().tolist() == [0, 1, 1, 1, 1]
    assert view[17]["action_is_pad"].int().tolist() == [0, 1, 1, 1, 1]


def test_act_loss_ignores_masked_targets(dataset_root):
    """The mask must reach ACT's own L1: changing a masked target leaves the loss unchanged, a valid one not."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.modeling_act import ACTPolicy

    stock = stock_dataset(dataset_root)
    view = TrainingView(stock, TrainingViewConfig(mode="labels"))
    cfg = tiny_training_act()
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
    stock = stock_dataset(dataset_root)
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
    stock = stock_dataset(dataset_root)
    absolute = TrainingView(stock, TrainingViewConfig(mode="labels"))
    view = TrainingView(stock, TrainingViewConfig(mode="labels"), relative_actions=True)
    for i in (0, 45, 52, 100):
        assert_items_equal(absolute[i], view[i], f"frame {i}")
    # Stats of every full in-episode chunk relative to its first state (not the base's absolute stats).
    actions = stock.hf_dataset.with_format("numpy")["action"]
    states = stock.hf_dataset.with_format("numpy")["observation.state"]
    rel = []
    start = 0
    for length, *_ in SEGMENT_EPISODES:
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

    config = tiny_training_act()
    config.input_features, config.output_features = policy_features(stock)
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


