"""`DiffusionResidualConfig`: the `diffusion_residual` policy type (a residual head on a frozen diffusion base)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from lerobot.configs.policies import PreTrainedConfig

from lerobot_dagger.policies.residual.configuration_residual import ResidualConfig


@PreTrainedConfig.register_subclass("diffusion_residual")
@dataclass
class DiffusionResidualConfig(ResidualConfig):
    """`--policy.type=diffusion_residual --policy.base_path=<a diffusion pretrained_model/>` (`ResidualConfig`)."""

    base_type: ClassVar[str] = "diffusion"
