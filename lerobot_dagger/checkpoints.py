"""Policy checkpoints on disk: find the `pretrained_model` folder a path means, and hash its weights."""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

from lerobot_dagger.errors import CheckpointNotFoundError


def resolve_checkpoint(path: str | Path) -> Path:
    """The `pretrained_model` folder meant by `path`: that folder itself, a checkpoint step folder
    (`.../checkpoints/005000`, holding `pretrained_model/`) or a training run folder (→ `checkpoints/last`).

    Raises `CheckpointNotFoundError` naming the path when none of them holds `config.json` + `model.safetensors`.
    """
    p = Path(path)
    for cand in (p, p / "pretrained_model", p / "checkpoints" / "last" / "pretrained_model"):
        if (cand / "config.json").is_file() and (cand / "model.safetensors").is_file():
            return cand.resolve()
    raise CheckpointNotFoundError(
        f"No policy checkpoint at {p}: expected config.json + model.safetensors in it, in its pretrained_model/, "
        f"or in checkpoints/last/pretrained_model/"
    )


@functools.lru_cache(maxsize=256)
def _file_hash(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()


def checkpoint_hash(path: str | Path) -> str:
    """Content hash "sha256:<hex>" of a policy checkpoint's weights (`model.safetensors`).

    `path` may be the `model.safetensors` file, a folder holding it, a checkpoint step folder (holding
    `pretrained_model/`) or a training run folder. Cached per (file, size, mtime), so calling it once per episode
    costs one `stat`. Raises `CheckpointNotFoundError` naming the path when there are no weights.
    """
    p = Path(path)
    candidates = (p, p / "model.safetensors", p / "pretrained_model" / "model.safetensors",
                  p / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    weights = next((c for c in candidates if c.is_file()), None)
    if weights is None:
        raise CheckpointNotFoundError(f"no model.safetensors at or under {p}")
    st = weights.stat()
    return _file_hash(str(weights.resolve()), st.st_size, st.st_mtime_ns)


def scene_for_policy(checkpoint: str | Path, scene):
    """`scene` (a `config.SceneSettings`) observing what the checkpoint's policy reads: object poses ("state") or its
    cameras at its image size (`envs.observation_settings`); `scene` itself when the policy reads neither."""
    import dataclasses
    import json

    from lerobot_dagger.envs import observation_settings

    inputs = json.loads((resolve_checkpoint(checkpoint) / "config.json").read_text()).get("input_features") or {}
    settings = observation_settings(inputs)
    return scene if settings is None else dataclasses.replace(scene, **settings)


def check_policy_features(checkpoint: str | Path, features: dict[str, dict], *, where: str) -> None:
    """Refuse a checkpoint whose input / output features the scene cannot give or take, naming both sides.

    `features`: the scene's LeRobot features (`SceneSettings.features`); camera shapes there are (H, W, C), a
    policy's (C, H, W). `where` names the scene in the message (e.g. "task=insertion, obs_type=state").
    Raises `DatasetMismatchError` before anything runs.
    """
    import json

    from lerobot_dagger.errors import DatasetMismatchError

    cfg = json.loads((resolve_checkpoint(checkpoint) / "config.json").read_text())
    wanted = {**(cfg.get("input_features") or {}), **(cfg.get("output_features") or {})}

    def policy_shape(ft: dict) -> tuple:
        shape = tuple(ft["shape"])
        return (shape[1], shape[2], shape[0]) if ft.get("type") == "VISUAL" and len(shape) == 3 else shape

    diffs = [f"{key}: the policy wants {policy_shape(ft)}, the scene gives "
             f"{tuple(features[key]['shape']) if key in features else 'nothing'}"
             for key, ft in sorted(wanted.items())
             if key not in features or policy_shape(ft) != tuple(features[key]["shape"])]
    if diffs:
        def fmt(d):
            return ", ".join(f"{k} {tuple(v)}" for k, v in d.items())

        ours = {k: f["shape"] for k, f in features.items() if k.startswith("observation.") or k == "action"}
        raise DatasetMismatchError(
            f"checkpoint {checkpoint} does not fit the scene ({where}): " + "; ".join(diffs)
            + f". Policy features: {fmt({k: policy_shape(f) for k, f in wanted.items()})}. "
            f"Scene features: {fmt(ours)}."
        )
