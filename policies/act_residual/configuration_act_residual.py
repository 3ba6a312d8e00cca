"""`ACTResidualConfig`: the `act_residual` policy type (a residual head on a frozen ACT base, `ResidualConfig`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from lerobot.configs.policies import PreTrainedConfig

from lerobot_dagger.policies.residual.configuration_residual import ResidualConfig


@PreTrainedConfig.register_subclass("act_residual")
@dataclass
class ACTResidualConfig(ResidualConfig):
    """`--policy.type=act_residual --policy.base_path=<a act pretrained_model/>`; every field is `ResidualConfig`'s."""

    base_type: ClassVar[str] = "act"
