"""Stochastic action chunks for doubt estimates: ACT with its dropout layers active, diffusion's own sampling.

ACT's `predict_action_chunk` puts the whole policy in eval mode before it predicts, so MC dropout needs its
`model` called directly with only the dropout layers in train mode (the VAE branch stays off: it keys on the
policy's own `training` flag). Diffusion samples from noise on every call, so its plain prediction is already a
stochastic pass. Both read LeRobot 0.6.1's attribute layout (`policy.model`, `config.image_features`).
"""

from __future__ import annotations

import contextlib

import torch
from lerobot.utils.constants import OBS_IMAGES
from torch import nn


@contextlib.contextmanager
def _dropout_active(module: nn.Module):
    layers = [m for m in module.modules() if isinstance(m, nn.Dropout)]
    for m in layers:
        m.train()
    try:
        yield len(layers)
    finally:
        for m in layers:
            m.eval()


def stochastic_chunk(policy, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """One stochastic prediction (B, chunk, action_dim) in normalized units for a preprocessed `batch`.

    ACT: dropout active (each batch row draws its own masks); raises `ValueError` when the policy has no dropout
    (`dropout=0`). Diffusion: its sampling from noise. Other types: `ValueError` naming the type.
    """
    if policy.config.type == "diffusion":
        return policy.predict_action_chunk(batch)
    if policy.config.type != "act":
        raise ValueError(f"no stochastic pass for policy type {policy.config.type!r}; expected 'act' or 'diffusion'")
    if not policy.config.dropout > 0:
        raise ValueError(f"ACT with dropout={policy.config.dropout} has no stochastic pass; set policy.dropout > 0")
    policy.eval()
    if policy.config.image_features:
        batch = dict(batch)
        batch[OBS_IMAGES] = [batch[key] for key in policy.config.image_features]
    with _dropout_active(policy.model):
        return policy.model(batch)[0]
