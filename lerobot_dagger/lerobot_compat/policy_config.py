"""`load_policy_config`: a saved policy's config, parsed as `PreTrainedConfig.from_pretrained` parses a local one.

LeRobot 0.6.1's `from_pretrained` re-writes `config.json` without its `type` key to a `NamedTemporaryFile(
delete=False)` for draccus and never removes it: one stray `/tmp/tmp*.json` per load, thousands in a session of
rollouts and evaluations. This does the same parse through a temporary folder that is removed afterwards.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import draccus
from huggingface_hub.constants import CONFIG_NAME
from lerobot.configs.policies import PreTrainedConfig


def load_policy_config(path: str | Path) -> PreTrainedConfig:
    """The `PreTrainedConfig` subclass instance saved in the `pretrained_model/` folder `path` (local only)."""
    config_file = Path(path) / CONFIG_NAME
    if not config_file.is_file():
        raise FileNotFoundError(f"{CONFIG_NAME} not found in {path}")
    config = json.loads(config_file.read_text())
    policy_type = config.pop("type", None)
    if policy_type is None:
        raise ValueError(f"Missing 'type' field in {config_file}")
    config_cls = PreTrainedConfig.get_choice_class(policy_type)
    with tempfile.TemporaryDirectory() as folder:
        untyped = Path(folder) / CONFIG_NAME
        untyped.write_text(json.dumps(config))
        with draccus.config_type("json"):
            return draccus.parse(config_cls, str(untyped), args=[])
