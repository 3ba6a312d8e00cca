"""`ResidualConfig`: the settings shared by every residual policy type (`act_residual`, `diffusion_residual`).

CR-DAgger (seed `003_43a7c11ab0ae2931.txt`; Xu et al. 2025, reference code yifan-hou/cr-dagger): a light MLP
predicts a short residual action sequence on top of a frozen base policy; trained on delta actions (label − base
action) where a correction was recorded and on zero residuals elsewhere. The reference's choices are the defaults:
MLP (256, 256, 256), GELU, dropout 0.1, horizon 5, AdamW 3e-4 with a cosine schedule and warm-up, a capped residual.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import ClassVar

from lerobot.configs.policies import PreTrainedConfig
from lerobot.optim.optimizers import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

from lerobot_dagger.checkpoints import resolve_checkpoint
from lerobot_dagger.errors import CheckpointNotFoundError, ConfigError
from lerobot_dagger.policies.residual.base_checkpoint import base_config


@dataclass
class ResidualConfig(PreTrainedConfig):
    """A residual head on a frozen base checkpoint (a subclass names the base type and registers the policy type).

    Units: actions are the base's raw action units (joint targets in rad, gripper in [0, 1]); `max_residual` is in
    those units. The head sees the base-normalized observation vectors and (optionally) the base's action chunk.
    """

    #: The policy type a base must have; set by each registered subclass.
    base_type: ClassVar[str] = ""

    # The base checkpoint: its `pretrained_model/` folder, a checkpoint step folder or its training run folder
    # (stored as the `pretrained_model/` folder it means; validated: exists, is a `base_type` checkpoint).
    base_path: str | None = None
    # File name → SHA-256 of the base folder, recorded when the residual is built; a changed base is refused.
    base_files: dict[str, str] = field(default_factory=dict)
    # Residual action steps predicted per call (the reference: 5); the base's chunk must be at least this long.
    horizon: int = 5
    # Steps of each composite chunk executed before the next base + residual query (<= horizon).
    n_action_steps: int = 5
    # Hidden layer widths of the head's MLP.
    hidden_dims: list[int] = field(default_factory=lambda: [256, 256, 256])
    # Dropout probability after each hidden layer.
    dropout: float = 0.1
    # Feed the base's action chunk (its first `horizon` steps, normalized) to the head, as the reference does.
    use_base_action: bool = True
    # Feed the actuator forces (`observation.effort`, recorded with `--scene.effort=true`), normalized by the
    # training data's stats, to the head: CR-DAgger's force input.
    use_effort: bool = False
    # Targets: label − base action where `intervention` is True and 0 elsewhere (CR-DAgger's zero-residual labels);
    # False: label − base action on every frame (a dataset without an `intervention` column).
    corrections_only: bool = True
    # Weight of the mean squared residual (in base-normalized units) added to the loss.
    l2_weight: float = 1e-3
    # Soft cap on each residual component: max_residual * tanh(r / max_residual) (the reference caps at 0.4 rad).
    max_residual: float = 0.4
    # Action dimensions the head corrects (None: all); the others keep the base's action exactly and carry no loss
    # (e.g. ALOHA's arm joints, leaving the grippers' open / close decisions to the base).
    corrected_dims: list[int] | None = None
    # AdamW learning rate of the head (its optimizer preset).
    optimizer_lr: float = 3e-4
    # AdamW weight decay of the head.
    optimizer_weight_decay: float = 1e-4
    # Warmup steps of the head's cosine schedule preset.
    scheduler_warmup_steps: int = 100
    # Decay steps of the head's cosine schedule.
    scheduler_decay_steps: int = 3000
    # Final LR of the head's cosine schedule.
    scheduler_decay_lr: float = 3e-6

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.base_path:  # any form a checkpoint argument takes; an unresolvable path fails in `check_base`
            with contextlib.suppress(CheckpointNotFoundError):
                self.base_path = str(resolve_checkpoint(self.base_path))
        checks = [
            ("horizon", self.horizon, isinstance(self.horizon, int) and self.horizon >= 1, "an integer >= 1"),
            ("n_action_steps", self.n_action_steps,
             isinstance(self.n_action_steps, int) and 1 <= self.n_action_steps <= self.horizon,
             f"an integer in [1, horizon={self.horizon}]"),
            ("hidden_dims", self.hidden_dims, all(isinstance(d, int) and d >= 1 for d in self.hidden_dims),
             "a list of integers >= 1"),
            ("dropout", self.dropout, 0.0 <= self.dropout < 1.0, "a float in [0, 1)"),
            ("l2_weight", self.l2_weight, self.l2_weight >= 0.0, "a float >= 0"),
            ("max_residual", self.max_residual, self.max_residual > 0.0, "a float > 0 (base action units)"),
            ("optimizer_lr", self.optimizer_lr, self.optimizer_lr > 0.0, "a float > 0"),
        ]
        if self.corrected_dims is not None:
            dims = self.corrected_dims
            checks.append(("corrected_dims", dims, len(dims) > 0 and len(set(dims)) == len(dims)
                           and all(isinstance(d, int) and d >= 0 for d in dims),
                           "a non-empty list of distinct action indices >= 0, or None for all"))
        for name, value, ok, expected in checks:
            if not ok:
                raise ConfigError(f"{self.type}.{name}={value!r} is invalid; expected {expected}")

    @property
    def base_n_obs_steps(self) -> int:
        """Observation steps the base consumes (1 for ACT; diffusion's `n_obs_steps`); read from its config."""
        return int(base_config(self.base_path).get("n_obs_steps", 1)) if self.base_path else 1

    @property
    def observation_delta_indices(self) -> list | None:
        steps = self.base_n_obs_steps
        return None if steps == 1 else list(range(1 - steps, 1))

    @property
    def action_delta_indices(self) -> list:
        return list(range(self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay)

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps, num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.optimizer_lr, decay_lr=self.scheduler_decay_lr,
        )

    def validate_features(self) -> None:
        if self.action_feature is None:
            raise ConfigError(f"{self.type} needs an 'action' output feature; got {list(self.output_features or {})}")
