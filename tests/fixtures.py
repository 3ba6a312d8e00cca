"""Builders shared by the tests (the one place tests and benchmarks share them): real env frames, datasets written
by the recorder or by stock LeRobot, tiny ACT / loop configs, and rerun recordings read back with rerun's own
reader (`rerun.experimental.RrdReader`)."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pandas as pd
import torch

from lerobot_dagger import schema
from lerobot_dagger.envs import TASKS
from lerobot_dagger.envs.aloha.experts import InsertionExpert
from lerobot_dagger.schema import ControlSource, Segment, dagger_features, observation_features


# ----------------------------------------------------------------------------------------------------- experts
def insertion_expert(*, far_reach: bool = True, waist_push: bool = True, **options) -> InsertionExpert:
    """The insertion expert (`options` as `InsertionExpert`'s) with its later recovery rules switched off where asked:
    `far_reach=False`, a raised arm reaches with the IK's Cartesian steps instead of going HOME first;
    `waist_push=False`, a far waist turn follows the IK's steps inside the friction dead band. Tests whose states
    were found with an earlier expert perturb with that one, so the states stay the same as the expert improves."""
    expert = InsertionExpert(TASKS["insertion"], **options)
    if not far_reach:
        expert._far_reach = lambda arm, plan, tool_pos: False
    if not waist_push:
        expert._waist_push = lambda arm, plan, tool_pos, joints: joints
    return expert


class CubePushedOffTable(gym.Wrapper):
    """A transfer-cube scene whose cube is sent sliding after every reset, a real push: its free joint's velocity set
    to 3 m/s along +x (then `mj_forward`), towards the table's edge at x = 0.3, so that it leaves the arms' reach
    within 50 steps whatever the arms do."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        u = self.env.unwrapped
        u.data.qvel[16] = 3.0  # the cube's free joint follows the two arms' 16 joint velocities
        mujoco.mj_forward(u.model, u.data)
        return obs, info


# ----------------------------------------------------------------------------------- real env frames, datasets
#: Steps of each `expert_window_frames` episode; the expert is in control for steps 10..19.
T = 30
#: Recorder features of a state-observation transfer-cube dataset.
STATE_FEATURES = {**observation_features(7), **dagger_features()}
#: A stock LeRobot demo set's features (no DAgger columns).
PLAIN_FEATURES = {**observation_features(7),
                  "action": {"dtype": "float32", "shape": (14,), "names": {"motors": schema.MOTOR_NAMES}}}


def expert_window_frames(env, seed: int) -> Iterator[dict]:
    """`T` recorder frames of a real transfer-cube env from `reset(seed)`: a slow sinusoid around the start pose,
    with the expert "in control" (labelled, intervention) for steps 10..19."""
    obs, _ = env.reset(seed=seed)
    q0 = obs["agent_pos"].astype(np.float32)
    for t in range(T):
        a = q0 + np.float32(0.05 * np.sin(t / 10))
        exp = 10 <= t < 20
        yield {**schema.observation_to_frame(obs, STATE_FEATURES), "action": a, "intervention": np.array([exp]),
               "control_source": np.array([int(exp)]), "expert_labeled": np.array([exp]), "policy_action": a,
               "expert_action": a if exp else np.full(14, np.nan, np.float32), "executed_action": a,
               "gate_score": np.array([np.nan], np.float32), "segment": np.array([0])}
        obs, *_ = env.step(a)


def env_episodes(n: int = 2) -> list[list[dict]]:
    """`n` episodes of `expert_window_frames` (seeds 0..n-1)."""
    from lerobot_dagger.envs import make_env

    env = make_env("transfer_cube", obs_type="state")
    eps = [list(expert_window_frames(env, s)) for s in range(n)]
    env.close()
    return eps


def record(rec, frames, **meta) -> int:
    """Add `frames` to the recorder `rec` and save them as one episode with `EpisodeMeta(**meta)`."""
    from lerobot_dagger.provenance import EpisodeMeta

    for f in frames:
        rec.add_frame(f)
    return rec.save_episode(EpisodeMeta(**meta))


def load_stock(root: Path, repo_id: str = "local/t"):
    """The dataset at `root` opened by stock LeRobot."""
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset(repo_id, root=root, video_backend="pyav")


def plain_dataset(root: Path, features: dict, n_eps: int, rng: np.random.Generator, intervention: bool = False,
                  length: int = 20) -> Path:
    """A dataset written by stock LeRobot only (a plain demo set, or with `intervention` a lerobot-rollout DAgger
    set), random values, `n_eps` episodes of `length` frames."""
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset.create(repo_id=f"local/{root.name}", fps=50, features=features, root=root,
                               robot_type="aloha", use_videos=False)
    for _ in range(n_eps):
        for t in range(length):
            f = {k: rng.standard_normal(v["shape"]).astype(np.float32) for k, v in PLAIN_FEATURES.items()}
            if intervention:
                f["intervention"] = np.array([5 <= t < 12])
            ds.add_frame({**f, "task": "cube"})
        ds.save_episode()
    ds.finalize()
    return root


#: The names stock aloha datasets give their 14 joints.
MOTORS = {"motors": schema.MOTOR_NAMES}
CUBE = "Transfer the cube from the right gripper to the left"


def foreign_dataset(root: Path, *, fps: int = 50, cameras: dict | None = None, state_dim: int = 14,
                    env_state: bool = True, n_eps: int = 2, length: int = 12, seed: int = 0) -> Path:
    """A dataset written by stock LeRobot only (`LeRobotDataset.create`, robot type unset, `next.done`), random
    values; `cameras` name → (H, W) as videos (then no object poses unless `env_state`)."""
    from lerobot.datasets import LeRobotDataset

    rng = np.random.default_rng(seed)
    feats = {"observation.state": {"dtype": "float32", "shape": (state_dim,), "names": MOTORS if state_dim == 14
                                   else None},
             "action": {"dtype": "float32", "shape": (14,), "names": MOTORS},
             "next.done": {"dtype": "bool", "shape": (1,), "names": None}}
    if env_state:
        feats["observation.environment_state"] = {"dtype": "float32", "shape": (7,), "names": None}
    for cam, (h, w) in (cameras or {}).items():
        feats[f"observation.images.{cam}"] = {"dtype": "video", "shape": (h, w, 3),
                                              "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create(repo_id=f"local/{root.name}", fps=fps, features=feats, root=root, use_videos=True)
    for _ in range(n_eps):
        for t in range(length):
            frame = {k: rng.standard_normal(v["shape"]).astype(np.float32) for k, v in feats.items()
                     if v["dtype"] == "float32"}
            frame["next.done"] = np.array([t == length - 1])
            for cam, (h, w) in (cameras or {}).items():
                frame[f"observation.images.{cam}"] = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
            ds.add_frame({**frame, "task": CUBE})
        ds.save_episode()
    ds.finalize()
    return root


def resumed_dataset(root: Path, frames: list[list[dict]]) -> Path:
    """A recorder dataset: `frames[0]`, `frames[1]` as round 1 (seeds 0, 1; success False, True), then reopened
    (several meta-episodes files) and `frames[0]` again as round 2 (seed 5, success)."""
    from lerobot_dagger.recorder import DaggerRecorder

    with DaggerRecorder.create(root, repo_id=f"local/{root.name}", fps=50, features=STATE_FEATURES, task="cube") as rec:
        for s, f in enumerate(frames[:2]):
            record(rec, f, round=1, strategy="hg_dagger", seed=s, success=bool(s))
    with DaggerRecorder.open(root) as rec:
        record(rec, frames[0], round=2, strategy="hg_dagger", seed=5, success=True)
    return root


def data_frames(root: Path) -> pd.DataFrame:
    """Every frame of a dataset's data files, as one DataFrame."""
    return pd.concat(pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet")))


# ---------------------------------------------------------------------------------------- tiny policies, runs
#: `tiny_act` as command-line overrides of a preset's or a CLI's `--policy.*` (ACT).
TINY_ACT_ARGS = ["--policy.dim_model=32", "--policy.n_heads=2", "--policy.dim_feedforward=64",
                 "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1", "--policy.n_vae_encoder_layers=1",
                 "--policy.chunk_size=5", "--policy.n_action_steps=5", "--policy.device=cpu",
                 "--policy.pretrained_backbone_weights=null"]


def tiny_act(**overrides):
    """A tiny state-observation ACT (trains a few steps in seconds on CPU)."""
    from lerobot.policies.act.configuration_act import ACTConfig

    kwargs = dict(
        dim_model=32, dim_feedforward=64, n_heads=2, n_encoder_layers=1, n_decoder_layers=1, n_vae_encoder_layers=1,
        chunk_size=5, n_action_steps=5, optimizer_lr=1e-3, pretrained_backbone_weights=None, push_to_hub=False,
        device="cpu",
    )
    return ACTConfig(**(kwargs | overrides))


def tiny_diffusion(**overrides):
    """A tiny state-observation diffusion policy reading 2 observations (trains a few steps in seconds on CPU)."""
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    kwargs = dict(
        n_obs_steps=2, horizon=8, n_action_steps=4, drop_n_last_frames=3, down_dims=(16, 32), kernel_size=3,
        n_groups=4, diffusion_step_embed_dim=16, num_train_timesteps=10, pretrained_backbone_weights=None,
        push_to_hub=False, device="cpu",
    )
    return DiffusionConfig(**(kwargs | overrides))


def tiny_run_config(out: Path | None, *, scene=None, collection=None, train=None, eval_episodes: int = 2, **overrides):
    """A `RunConfig` of the loop at tiny size: 20-step episodes, 2 demos, 1 round of 2 β-DAgger rollouts."""
    from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

    from lerobot_dagger.config import CollectionSettings, EvalSettings, SceneSettings, TrainSettings
    from lerobot_dagger.loop import RunConfig
    from lerobot_dagger.strategies import DAggerConfig

    cosine = CosineDecayWithWarmupSchedulerConfig(num_warmup_steps=0, num_decay_steps=4, peak_lr=1e-3, decay_lr=1e-5)
    base = dict(
        output_dir=out, scene=scene or SceneSettings(episode_length=20), collection=collection or CollectionSettings(),
        initial_demos=2, rounds=1, episodes_per_round=2, eval=EvalSettings(episodes=eval_episodes), policy=tiny_act(),
        strategy=DAggerConfig(beta=0.5),
        train=train or TrainSettings(steps=4, round_steps=3, batch_size=4, log_freq=2, scheduler=cosine),
    )
    return RunConfig(**(base | overrides))


def tiny_gated_strategy(name: str):
    """A gated strategy's config with a tiny gate network (and doubt) for the tiny loop."""
    from lerobot_dagger.gating.doubt import DoubtSettings
    from lerobot_dagger.gating.networks import GateNetSettings
    from lerobot_dagger.strategies import (
        EnsembleDAggerConfig,
        LazyDAggerConfig,
        SafeDAggerConfig,
        ThriftyDAggerConfig,
    )

    net = GateNetSettings(steps=20, hidden=[8])
    return {
        "ensemble_dagger": lambda: EnsembleDAggerConfig(gate_net=net, doubt=DoubtSettings("ensemble", members=2)),
        "safe_dagger": lambda: SafeDAggerConfig(gate_net=net),
        "lazy_dagger": lambda: LazyDAggerConfig(gate_net=net),
        "thrifty_dagger": lambda: ThriftyDAggerConfig(gate_net=net, doubt=DoubtSettings(passes=3), alpha=0.2),
    }[name]()


# ------------------------------------------------------------------------------------ training view datasets
SEGMENTS_REPO_ID = "local/dagger_test"
CHUNK = 5
#: (length, round, labelled segments [start, end), intervention segments [start, end)) per episode.
SEGMENT_EPISODES = [
    (40, 0, [(0, 40)], [(0, 40)]),  # demo: all expert, all in control (frame 0 is no onset)
    (30, 1, [(10, 13), (20, 28)], [(10, 13), (20, 28)]),  # a 3-frame correction (< chunk) and an 8-frame one
    (50, 2, [(5, 7), (15, 18), (30, 45)], [(5, 7), (30, 45)]),  # (15, 18): labelled, expert not in control
]
EXPERT_OFFSET = 0.25  # expert actions = policy action + this, so labels and autonomous actions differ


def _in_segments(segments, t) -> bool:
    return any(a <= t < b for a, b in segments)


def smooth_action(q0: np.ndarray, t: int) -> np.ndarray:
    """(14,) the policy's action at step t of a `segments_dataset` episode: a slow sinusoid around `q0`."""
    return (q0 + 0.1 * np.sin(t / 10.0 + np.arange(14) / 3.0)).astype(np.float32)


def segments_dataset(root: Path, episodes=SEGMENT_EPISODES, cameras: dict | None = None) -> Path:
    """A stock-written LeRobot dataset of real transfer-cube rollouts under `smooth_action`, with the label and
    intervention segments of `episodes` (labels = the action + `EXPERT_OFFSET`), optional random camera images."""
    from lerobot.datasets import LeRobotDataset

    from lerobot_dagger.envs import make_env

    features = observation_features(7, cameras, use_videos=False) | dagger_features()
    ds = LeRobotDataset.create(
        repo_id=SEGMENTS_REPO_ID, root=root, fps=50, features=features, robot_type="aloha", use_videos=False
    )
    env = make_env("transfer_cube", obs_type="state")
    rng = np.random.default_rng(0)
    for ep, (length, rnd, labelled, intervention) in enumerate(episodes):
        obs, _ = env.reset(seed=ep)
        q0 = obs["agent_pos"].astype(np.float32)
        for t in range(length):
            pol = smooth_action(q0, t)
            exp = pol + EXPERT_OFFSET
            lab, itv = _in_segments(labelled, t), _in_segments(intervention, t)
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


def tiny_training_act(**overrides):
    """`tiny_act` with chunks of `CHUNK` and a small latent (the training tests' policy)."""
    return tiny_act(**({"latent_dim": 8, "chunk_size": CHUNK, "n_action_steps": CHUNK} | overrides))


def stock_dataset(root, episodes=None, action_deltas=range(CHUNK), obs_deltas=None):
    """The stock dataset as LeRobot's trainer builds it, with windows on `action` and (optionally) every obs key."""
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata

    dt = {"action": [d / 50 for d in action_deltas]}
    if obs_deltas is not None:
        meta = LeRobotDatasetMetadata(SEGMENTS_REPO_ID, root=root)
        obs_keys = [k for k in meta.features if k.startswith("observation.")]
        dt |= {k: [d / 50 for d in obs_deltas] for k in obs_keys}
    return LeRobotDataset(SEGMENTS_REPO_ID, root=root, episodes=episodes, delta_timestamps=dt, return_uint8=True)


def policy_features(dataset) -> tuple[dict, dict]:
    """(input_features, output_features) of a policy trained on `dataset`, as LeRobot's `make_policy` sets them."""
    from lerobot.configs.types import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    features = dataset_to_policy_features(dataset.meta.features)
    outputs = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    return {k: f for k, f in features.items() if k not in outputs}, outputs


def assert_items_equal(a: dict, b: dict, where: str) -> None:
    assert a.keys() == b.keys(), f"{where}: keys differ: {a.keys() ^ b.keys()}"
    for k in a:
        if isinstance(a[k], str):
            assert a[k] == b[k], f"{where}: {k}"
            continue
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, (
            f"{where}: {k} {a[k].dtype}{tuple(a[k].shape)} vs {b[k].dtype}{tuple(b[k].shape)}"
        )
        assert torch.equal(a[k].nan_to_num(7.0), b[k].nan_to_num(7.0)), f"{where}: {k} values differ"




# ------------------------------------------------------------------------------------------- rerun recordings

FPS = 50
# Two episodes; per episode: length, frames [a, b) where the expert intervenes.
EPISODES = [(12, (4, 8)), (9, (2, 5))]
LIVE_PARAMS = {"tau_sup": 0.05, "tau_auto": 0.2, "beta": 0.5, "threshold": 0.1}


def make_frame(rng: np.random.Generator, i: int, span: tuple[int, int], rnd: int, *, dagger: bool = True) -> dict:
    """Frame `i` of an episode whose expert intervenes on frames [span[0], span[1])."""
    iv = span[0] <= i < span[1]
    frame = {
        "observation.state": rng.normal(size=14).astype(np.float32),
        "observation.environment_state": rng.normal(size=7).astype(np.float32),
        "observation.images.top": rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
        "action": rng.normal(size=14).astype(np.float32),
    }
    if dagger:
        frame |= {
            "intervention": np.array([iv]),
            "control_source": np.array([int(ControlSource.EXPERT if iv else ControlSource.POLICY)]),
            "expert_labeled": np.array([iv]),
            "policy_action": rng.normal(size=14).astype(np.float32),
            # The expert is only asked while it intervenes: NaN elsewhere (must show as gaps).
            "expert_action": (rng.normal(size=14) if iv else np.full(14, np.nan)).astype(np.float32),
            "executed_action": rng.normal(size=14).astype(np.float32),
            "gate_score": np.array([i / 10], np.float32),
            "segment": np.array([int(Segment.RECOVERY if iv else Segment.NONE)]),
            "dagger_round": np.array([rnd]),
        }
    return frame


def make_dataset(root: Path, *, dagger: bool = True) -> Path:
    """A LeRobot dataset of `EPISODES` (episode k in round k), with the DAgger features or without them."""
    from lerobot.datasets import LeRobotDataset

    features = observation_features(7, {"top": (48, 64)}, use_videos=False)
    features |= dagger_features() if dagger else {"action": dagger_features()["action"]}
    ds = LeRobotDataset.create(repo_id=f"local/{root.name}", root=root, fps=FPS, features=features,
                               robot_type="aloha", use_videos=False)
    rng = np.random.default_rng(0)
    for ep, (n, span) in enumerate(EPISODES):
        for i in range(n):
            ds.add_frame(make_frame(rng, i, span, rnd=ep, dagger=dagger) | {"task": "insert the peg"})
        ds.save_episode()
    ds.finalize()
    return root


def record_live(path: Path) -> Path:
    """`EPISODES` logged through a `LiveView` as the loop would (round 2, `LIVE_PARAMS`, episode 0 succeeds)."""
    from lerobot_dagger.rerun_logging import LiveView

    rng = np.random.default_rng(1)
    with LiveView("lerobot_dagger_test", save_path=path, spawn=True) as view:  # no display here: saves
        for ep, (n, span) in enumerate(EPISODES):
            view.start_episode({"episode_index": ep, "round": 2, "strategy": "ensemble_dagger", "params": LIVE_PARAMS})
            for i in range(n):
                view.log_frame(make_frame(rng, i, span, rnd=2), step=i)
            view.end_episode(success=ep == 0)
    return path


def read_entities(path: Path) -> dict[str, dict[str, list]]:
    """entity path → {"scalars": [(frame_index, index, value)], "clears": [...], "components": set, ...}."""
    from rerun.experimental import RrdReader

    out: dict[str, dict] = defaultdict(lambda: {"scalars": [], "clears": [], "components": set(), "texts": []})
    for chunk in RrdReader(path).stream():
        e = out[chunk.entity_path.lstrip("/")]
        for row in chunk.to_record_batch().to_pylist():
            e["components"] |= {k for k in row if ":" in k and row[k] is not None}
            t = (row.get("frame_index"), row.get("index"))
            if row.get("Scalars:scalars") is not None:
                e["scalars"].append((*t, row["Scalars:scalars"]))
            if row.get("Clear:is_recursive") is not None:
                e["clears"].append(t)
            for key in ("TextDocument:text", "TextLog:text"):
                if row.get(key) is not None:
                    e["texts"].append(row[key][0])
    for e in out.values():
        e["scalars"].sort(key=lambda r: (r[1] is None, r[1], r[0]))
    return out


def read_blueprint(path: Path) -> list[tuple[str, str, str]]:
    """(view class, display name, origin) of every view in the file's blueprint, plus ("timeline", name, "")."""
    from rerun.experimental import RrdReader

    reader = RrdReader(path)
    (bp_store,) = reader.blueprints()
    views = []
    for chunk in reader.stream(store=bp_store):
        for row in chunk.to_record_batch().to_pylist():
            if row.get("ViewBlueprint:class_identifier"):
                views.append((row["ViewBlueprint:class_identifier"][0], row["ViewBlueprint:display_name"][0],
                              row["ViewBlueprint:space_origin"][0]))
            if row.get("TimePanelBlueprint:timeline"):
                views.append(("timeline", row["TimePanelBlueprint:timeline"][0], ""))
    return views
