"""`DiffusionResidualPolicy`: the `diffusion_residual` policy (`ResidualPolicy` on a frozen diffusion base)."""

from __future__ import annotations

from lerobot_dagger.policies.diffusion_residual.configuration_diffusion_residual import DiffusionResidualConfig
from lerobot_dagger.policies.residual.modeling_residual import ResidualPolicy


class DiffusionResidualPolicy(ResidualPolicy):
    """Frozen diffusion base + residual MLP; see `ResidualPolicy` for the composite action and the training targets."""

    config_class = DiffusionResidualConfig
    name = "diffusion_residual"
