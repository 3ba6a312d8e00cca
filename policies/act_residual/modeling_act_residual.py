"""`ACTResidualPolicy`: the `act_residual` policy (`ResidualPolicy` on a frozen ACT base)."""

from __future__ import annotations

from lerobot_dagger.policies.act_residual.configuration_act_residual import ACTResidualConfig
from lerobot_dagger.policies.residual.modeling_residual import ResidualPolicy


class ACTResidualPolicy(ResidualPolicy):
    """Frozen ACT base + residual MLP; see `ResidualPolicy` for the composite action and the training targets."""

    config_class = ACTResidualConfig
    name = "act_residual"
