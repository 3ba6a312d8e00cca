"""The frozen base of a residual policy: its checkpoint folder, the content hashes that pin it, and loading it.

A residual is only meaningful on the exact base it was trained on, so the residual's config records a SHA-256 per
file of the base's `pretrained_model/` folder (weights, config, processor pipelines and their normalization stats)
and refuses to load when any of them changed.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lerobot_dagger.errors import CheckpointNotFoundError, ConfigError

#: Files of a `pretrained_model/` folder that do not change what the base computes.
UNPINNED_FILES = ("train_config.json", "README.md")


class BaseCheckpointChangedError(ConfigError):
    """The base checkpoint a residual names has different content from when the residual was built."""


def base_config(path: str | Path) -> dict:
    """The base's `config.json` as a dict (its `type` says `act` / `diffusion`)."""
    config = Path(path) / "config.json"
    if not config.is_file():
        raise CheckpointNotFoundError(f"base_path={str(path)!r} holds no policy checkpoint (missing {config})")
    return json.loads(config.read_text())


def file_hashes(path: str | Path) -> dict[str, str]:
    """SHA-256 (hex) of every file of a `pretrained_model/` folder but `UNPINNED_FILES`, by file name."""
    out = {}
    for file in sorted(Path(path).iterdir()):
        if file.is_file() and file.name not in UNPINNED_FILES:
            out[file.name] = hashlib.sha256(file.read_bytes()).hexdigest()
    return out


def check_base(path: str | None, expected_type: str, pinned: dict[str, str]) -> dict[str, str]:
    """Validate a residual's base and return its file hashes.

    Args:
        path: the base's `pretrained_model/` folder.
        expected_type: the policy type the residual accepts as base (`act` / `diffusion`).
        pinned: file → hash recorded when the residual was built; empty = not built yet (nothing to compare).

    Raises:
        ConfigError: no path given, or the base is of another type.
        CheckpointNotFoundError: the folder holds no checkpoint.
        BaseCheckpointChangedError: a pinned file changed, vanished or appeared (the message names each).
    """
    if not path:
        raise ConfigError(f"base_path={path!r} is invalid; expected the `pretrained_model/` folder of a trained "
                          f"{expected_type!r} policy")
    kind = base_config(path).get("type")
    if kind != expected_type:
        raise ConfigError(f"base_path={str(path)!r} holds a {kind!r} policy; expected a {expected_type!r} checkpoint")
    hashes = file_hashes(path)
    if pinned and hashes != pinned:
        changed = sorted(n for n in set(pinned) | set(hashes) if pinned.get(n) != hashes.get(n))
        what = ", ".join(f"{n} ({'missing now' if n not in hashes else 'new' if n not in pinned else 'changed'})"
                         for n in changed)
        raise BaseCheckpointChangedError(
            f"The base checkpoint {path} changed since this residual was trained on it: {what}. A residual is only "
            f"valid on the exact base it corrects; retrain the residual or restore the base"
        )
    return hashes


@dataclass
class Base:
    """A loaded base policy, frozen (eval mode, no gradients), with its own saved processors."""

    policy: Any
    preprocessor: Any
    postprocessor: Any


def load_base(path: str | Path, device: str) -> Base:
    """The base policy and its processors exactly as saved (its own normalization stats, not the residual's data)."""
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from lerobot_dagger.lerobot_compat.policy_config import load_policy_config

    config = load_policy_config(path)
    config.device = device
    policy = get_policy_class(config.type).from_pretrained(path, config=config)
    policy.eval()
    policy.requires_grad_(False)
    preprocessor, postprocessor = make_pre_post_processors(
        config, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": device}}
    )
    return Base(policy, preprocessor, postprocessor)
