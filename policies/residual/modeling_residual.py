"""`ResidualPolicy`: a frozen base policy plus a light MLP that predicts a short residual action sequence.

Composite action (CR-DAgger, seed `003_43a7c11ab0ae2931.txt`): a_t+k = base_t+k + r_k for k < `horizon`, where the
base chunk is predicted from the current observation and r = head(observation, base chunk). The base runs through
its own saved processors (its normalization statistics are never replaced) and is excluded from the residual's
parameters, state dict and train/eval switching; `save_pretrained` writes only the head, and the config names the
base by path and per-file hash (`base_checkpoint`).

Training targets (raw action units, per frame t of the batch and step k of its action window):
    target_k = action_t+k − base_chunk(obs_t)_k   where `intervention`_t is True (a correction was recorded),
    target_k = 0                                  elsewhere (CR-DAgger's zero-residual labels),
with the base chunk recomputed from the frame's observation at training time (the same function the composite
uses at inference, so training and inference see the same base input). The flag is the frame's own: a window that
starts before a correction's onset is all zeros. Action dimensions outside `corrected_dims` have residual and target 0
(the composite keeps the base's action there) and do not count; nor do padded steps (past the episode's end). Loss: mean
squared error in base-normalized units (action / base action std) + `l2_weight` × the mean squared residual.
"""

from __future__ import annotations

import collections

import torch
from lerobot.configs.types import FeatureType
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import NormalizerProcessorStep
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from lerobot_dagger.errors import ConfigError
from lerobot_dagger.policies.residual.base_checkpoint import check_base, load_base
from lerobot_dagger.policies.residual.configuration_residual import ResidualConfig
from lerobot_dagger.schema import INTERVENTION, OBS_EFFORT


class ResidualMLP(nn.Sequential):
    """Linear / GELU / Dropout layers applied through their functional forms: the same parameters, state dict and
    outputs as the `nn.Sequential` of those modules, without the per-module call overhead, and without dropout's
    call in eval mode (together about half of a small head's inference time on CPU, where the head runs once per
    composite chunk). The GELUs use the tanh approximation (a quarter of the exact one's time on CPU)."""

    def forward(self, x: Tensor) -> Tensor:
        for layer in self:
            if isinstance(layer, nn.Linear):
                x = torch.addmm(layer.bias, x, layer.weight.t()) if x.ndim == 2 else nn.functional.linear(
                    x, layer.weight, layer.bias)
            elif isinstance(layer, nn.GELU):
                x = nn.functional.gelu(x, approximate=layer.approximate)
            elif self.training:
                x = nn.functional.dropout(x, layer.p, True)
        return x


def residual_mlp(in_dim: int, hidden: list[int], out_dim: int, dropout: float) -> ResidualMLP:
    """MLP with GELU and dropout after every hidden layer; the output layer starts at zero (composite = base)."""
    layers, width = [], in_dim
    for h in hidden:
        layers += [nn.Linear(width, h), nn.GELU(approximate="tanh"), nn.Dropout(dropout)]
        width = h
    out = nn.Linear(width, out_dim)
    nn.init.zeros_(out.weight)
    nn.init.zeros_(out.bias)
    return ResidualMLP(*layers, out)


def residual_targets(action: Tensor, base: Tensor, corrected: Tensor | None) -> Tensor:
    """(B, H, A) training targets: `action − base` on frames flagged `corrected` ((B,) or (B, 1) bool; None = all),
    exactly 0 on the others."""
    target = action - base
    if corrected is None:
        return target
    keep = corrected.to(target.device).reshape(-1).bool()[:, None, None]
    return torch.where(keep, target, torch.zeros_like(target))


def _action_std(preprocessor) -> Tensor:
    """(A,) std of the base's training actions, from its saved normalizer (the residual's unit of scale)."""
    for step in preprocessor.steps:
        if isinstance(step, NormalizerProcessorStep) and ACTION in (step.stats or {}):
            return torch.as_tensor(step.stats[ACTION]["std"], dtype=torch.float32).clamp_min(1e-3)
    raise ConfigError("the base checkpoint's preprocessor has no normalization stats for 'action'")


class ResidualPolicy(PreTrainedPolicy):
    """The shared implementation of the residual policy types (registered by their subclasses, not by itself)."""

    config_class = ResidualConfig
    name = "residual"

    def __init__(self, config: ResidualConfig, dataset_stats=None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.base_files = check_base(config.base_path, config.base_type, config.base_files)
        base = load_base(config.base_path, config.device or "cpu")
        # Held outside the module tree: not a parameter, not in the state dict, never switched to train mode.
        object.__setattr__(self, "base", base.policy)
        object.__setattr__(self, "base_preprocessor", base.preprocessor)
        object.__setattr__(self, "base_postprocessor", base.postprocessor)
        base_cfg = base.policy.config
        self.base_n_obs_steps = int(getattr(base_cfg, "n_obs_steps", 1))  # read once, not per control step
        self.base_chunk_length = getattr(base_cfg, "chunk_size", None) or base_cfg.n_action_steps
        if config.horizon > self.base_chunk_length:
            raise ConfigError(f"{config.type}.horizon={config.horizon} is invalid; the base predicts "
                              f"{self.base_chunk_length} actions per chunk, expected horizon <= that")
        # Effort enters only through `use_effort` (with its own stats), even where the base's inputs list it.
        self.vector_keys = sorted(k for k, f in base_cfg.input_features.items() if k != OBS_EFFORT
                                  and f.type in (FeatureType.STATE, FeatureType.ENV) and len(f.shape) == 1)
        if not self.vector_keys:
            raise ConfigError(f"the base at {config.base_path} has no state / environment-state input for the head")
        self.action_dim = base_cfg.output_features[ACTION].shape[0]
        self.register_buffer("action_std", _action_std(base.preprocessor), persistent=False)
        self.register_buffer("dim_mask", self._dim_mask(config), persistent=False)
        # The head's output in base-std units → tanh's argument of the soft cap, in one multiplication; the cap is
        # 0 on the dimensions the head does not correct.
        self.register_buffer("cap_scale", self.action_std / config.max_residual, persistent=False)
        self.register_buffer("cap", config.max_residual * self.dim_mask, persistent=False)
        in_dim = sum(base_cfg.input_features[k].shape[0] for k in self.vector_keys)
        if config.use_effort:
            in_dim += self._effort_normalization(config, dataset_stats)
        if config.use_base_action:
            in_dim += config.horizon * self.action_dim
        self.head = residual_mlp(in_dim, list(config.hidden_dims), config.horizon * self.action_dim, config.dropout)
        self.reset()

    def _dim_mask(self, config: ResidualConfig) -> Tensor:
        """(A,) 1.0 on the action dimensions the head corrects (`corrected_dims`; all when None), 0.0 elsewhere."""
        if config.corrected_dims is None:
            return torch.ones(self.action_dim)
        outside = [d for d in config.corrected_dims if d >= self.action_dim]
        if outside:
            raise ConfigError(f"{config.type}.corrected_dims={config.corrected_dims} is invalid: {outside} outside "
                              f"the base's {self.action_dim} action dimensions; expected indices in "
                              f"[0, {self.action_dim})")
        mask = torch.zeros(self.action_dim)
        mask[list(config.corrected_dims)] = 1.0
        return mask

    def _effort_normalization(self, config: ResidualConfig, dataset_stats) -> int:
        """Register the effort input's mean / std (saved with the head: the base never saw effort); its size."""
        feature = (config.input_features or {}).get(OBS_EFFORT)
        if feature is None:
            raise ConfigError(f"{config.type}.use_effort=True needs {OBS_EFFORT!r} among the inputs (a dataset "
                              f"recorded with --scene.effort=true); inputs: {sorted(config.input_features or {})}")
        dim = feature.shape[0]
        stats = (dataset_stats or {}).get(OBS_EFFORT)
        mean = torch.zeros(dim) if stats is None else torch.as_tensor(stats["mean"], dtype=torch.float32)
        std = torch.ones(dim) if stats is None else torch.as_tensor(stats["std"], dtype=torch.float32)
        self.register_buffer("effort_mean", mean.reshape(dim))
        self.register_buffer("effort_std", std.reshape(dim).clamp_min(1e-3))
        return dim

    # ------------------------------------------------------------------------------------------ torch plumbing
    def _apply(self, fn, *args, **kwargs):
        self.base._apply(fn, *args, **kwargs)  # .to(device) / .float() move the base too
        return super()._apply(fn, *args, **kwargs)

    def get_optim_params(self) -> dict:
        return self.head.parameters()

    def reset(self) -> None:
        self._queue: collections.deque = collections.deque()
        self._history: collections.deque = collections.deque(maxlen=self.base_n_obs_steps)

    # ------------------------------------------------------------------------------------------------- model
    @torch.no_grad()
    def base_chunk(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """The base's first `horizon` raw actions (B, horizon, A) and its normalized observation batch.

        `batch`: raw observations as the base takes them ((B, D), or (B, n_obs_steps, D) for a diffusion base).
        """
        device = self.action_std.device
        observations = {k: v for k, v in batch.items() if k.startswith("observation.")}
        if self.base_n_obs_steps > 1:
            self.base.reset()  # a diffusion base then predicts from the batch, not from its own queues
        normalized = self.base_preprocessor(observations)
        chunk = self.base_postprocessor(self.base.predict_action_chunk(normalized)[:, : self.config.horizon])
        return chunk.to(device), normalized

    def residual(self, normalized: dict[str, Tensor], base_chunk: Tensor, effort: Tensor | None = None) -> Tensor:
        """(B, horizon, A) residual in raw action units, soft-capped at ±`max_residual`, 0 outside `corrected_dims`.

        `normalized`: the base preprocessor's output (the base's inputs, normalized by its stats); `base_chunk`:
        (B, >= horizon, A) raw base actions (its first `horizon` are read); `effort`: the raw `observation.effort`
        (needed with `use_effort`).
        """
        cfg = self.config
        device = self.action_std.device
        parts = [normalized[k].to(device) for k in self.vector_keys]
        if cfg.use_effort:
            parts.append((effort.to(device) - self.effort_mean) / self.effort_std)
        parts = [p[:, -1] if p.ndim == 3 else p for p in parts]  # the current step of an observation window
        if cfg.use_base_action:
            parts.append((base_chunk[:, : cfg.horizon] / self.action_std).flatten(1))
        out = self.head(torch.cat(parts, dim=-1)).view(-1, cfg.horizon, self.action_dim)
        return self.cap * torch.tanh(out * self.cap_scale)  # max_residual * tanh(out * std / max_residual), masked

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        cfg = self.config
        base, normalized = self.base_chunk(batch)
        pred = self.residual(normalized, base, batch.get(OBS_EFFORT))
        corrected = None
        if cfg.corrections_only:
            if INTERVENTION not in batch:
                raise ConfigError(
                    f"{cfg.type}.corrections_only=True needs the per-frame {INTERVENTION!r} flag in the batch (a "
                    f"DAgger dataset, through this policy's own preprocessor); set corrections_only=False to "
                    f"train on label − base on every frame"
                )
            corrected = batch[INTERVENTION]
        target = residual_targets(batch[ACTION], base, corrected) * self.dim_mask
        valid = ~batch.get(f"{ACTION}_is_pad", torch.zeros(target.shape[:2], dtype=torch.bool)).to(target.device)
        weight = valid[..., None].float()
        count = weight.sum().clamp_min(1.0) * self.dim_mask.sum()
        mse = ((((pred - target) / self.action_std) ** 2) * weight).sum() / count
        l2 = (((pred / self.action_std) ** 2) * weight).sum() / count
        loss = mse + cfg.l2_weight * l2
        fraction = 1.0 if corrected is None else corrected.float().mean().item()
        return loss, {"mse": mse.item(), "l2": l2.item(), "corrected_fraction": fraction}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, horizon, A) composite actions (raw units): the base's first `horizon` actions plus the residual."""
        base, normalized = self.base_chunk(batch)
        return base + self.residual(normalized, base, batch.get(OBS_EFFORT))

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, A): the next queued composite action; a new chunk every `n_action_steps` steps (as ACT's)."""
        steps = self.base_n_obs_steps
        if steps > 1:  # a diffusion base takes a window of observations: keep it here, as its own queues would
            current = {k: v for k, v in batch.items() if k.startswith("observation.")}
            while len(self._history) < steps:
                self._history.append(current)
            self._history.append(current)
            batch = {k: torch.stack([h[k] for h in self._history], dim=1) for k in current}
        if not self._queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))
        return self._queue.popleft()
