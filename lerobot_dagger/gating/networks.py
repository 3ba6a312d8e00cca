"""The gates' small networks: a discrepancy classifier and ThriftyDAgger's twin success-Q, both MLPs on state features.

Inputs are observation feature vectors (the concatenated `observation.state` and `observation.environment_state`,
standardized with the training frames' mean / std, which are saved with the weights). Training is full-batch
free: fixed optimizer steps on random minibatches from an explicit seed, so the same frames and seed give the
same weights. Everything runs on CPU in seconds (a few thousand steps of a 2×128 MLP).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from lerobot_dagger.errors import ConfigError


@dataclass
class GateNetSettings:
    """A gate network and its training (`--strategy.gate_net.*`)."""

    # Hidden layer widths of the MLP.
    hidden: list[int] = field(default_factory=lambda: [128, 128])
    # Optimizer steps per fit.
    steps: int = 2000
    # Frames per step.
    batch_size: int = 256
    # Adam learning rate.
    lr: float = 1e-3
    # Fraction of episodes held out for the gate's validation metrics (accuracy / AUROC per round).
    val_fraction: float = 0.2

    def validate(self) -> None:
        if not self.hidden or any(not isinstance(h, int) or h < 1 for h in self.hidden):
            raise ConfigError(f"gate_net.hidden={self.hidden!r} is invalid; expected a non-empty list of ints >= 1")
        for name in ("steps", "batch_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"gate_net.{name}={value!r} is invalid; expected an integer >= 1")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"gate_net.lr={self.lr!r} is invalid; expected a number > 0")
        if not 0 <= self.val_fraction < 1:
            raise ConfigError(f"gate_net.val_fraction={self.val_fraction!r} is invalid; expected a fraction in [0, 1)")


def mlp(in_dim: int, hidden: list[int], out_dim: int) -> nn.Sequential:
    layers, d = [], in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class Standardizer(nn.Module):
    """x → (x − mean) / std with the training frames' statistics (buffers, saved with the weights)."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, x: np.ndarray) -> Standardizer:
        self.mean.copy_(torch.as_tensor(x.mean(0), dtype=torch.float32))
        self.std.copy_(torch.as_tensor(np.maximum(x.std(0), 1e-6), dtype=torch.float32))
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class DiscrepancyClassifier(nn.Module):
    """P(the learner's action is off by more than the fit threshold | state features): (N, F) → (N,) in [0, 1]."""

    def __init__(self, in_dim: int, hidden: list[int]):
        super().__init__()
        #: constructor arguments (saved with the weights by `bundle`)
        self.spec = {"kind": "classifier", "in_dim": int(in_dim), "hidden": list(hidden)}
        self.norm = Standardizer(in_dim)
        self.net = mlp(in_dim, hidden, 1)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(self.norm(x)).squeeze(-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(x))


class TwinQ(nn.Module):
    """ThriftyDAgger's success estimate Q(s, a) ∈ [0, 1]: two sigmoid heads on (state features, action); the
    estimate is their minimum (pessimistic, as the twin-Q trick is meant)."""

    def __init__(self, state_dim: int, action_dim: int, hidden: list[int]):
        super().__init__()
        self.spec = {"kind": "twin_q", "state_dim": int(state_dim), "action_dim": int(action_dim),
                     "hidden": list(hidden)}
        self.norm = Standardizer(state_dim + action_dim)
        self.q1 = mlp(state_dim + action_dim, hidden, 1)
        self.q2 = mlp(state_dim + action_dim, hidden, 1)

    def heads(self, x: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.norm(torch.cat([x, a], dim=-1))
        return torch.sigmoid(self.q1(z)).squeeze(-1), torch.sigmoid(self.q2(z)).squeeze(-1)

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        q1, q2 = self.heads(x, a)
        return torch.minimum(q1, q2)


def build(spec: dict) -> nn.Module:
    """A gate network from its `spec` (untrained; load its state dict next)."""
    if spec["kind"] == "classifier":
        return DiscrepancyClassifier(spec["in_dim"], spec["hidden"])
    if spec["kind"] == "twin_q":
        return TwinQ(spec["state_dim"], spec["action_dim"], spec["hidden"])
    raise ValueError(f"unknown gate network kind {spec['kind']!r}; expected 'classifier' or 'twin_q'")


@contextlib.contextmanager
def _one_thread():
    """Small MLPs gain nothing from intra-op threads, and lose a lot when another process holds a core."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _tensor(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float32))


def train_classifier(x: np.ndarray, y: np.ndarray, settings: GateNetSettings, *, seed: int) -> DiscrepancyClassifier:
    """Fit a `DiscrepancyClassifier` on features `x` (N, F) and booleans `y` (N,) with BCE (as LazyDAgger's
    reference: unweighted, so P(unsafe) stays calibrated and `decision = 0.5` means "more likely off than not")."""
    settings.validate()
    gen = torch.Generator().manual_seed(int(seed))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        model = DiscrepancyClassifier(x.shape[1], list(settings.hidden))
    model.norm.fit(x)
    xt, yt = _tensor(x), _tensor(y.astype(np.float32))
    opt = torch.optim.Adam(model.parameters(), lr=settings.lr)
    loss_fn = nn.BCEWithLogitsLoss()
    with _one_thread():
        for _ in range(settings.steps):
            idx = torch.randint(len(xt), (min(settings.batch_size, len(xt)),), generator=gen)
            loss = loss_fn(model.logits(xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    return model.eval()


@dataclass(frozen=True)
class Transitions:
    """Episodes as (s, a, r, s', done) for the success-Q: features (N, F), actions (N, A) executed, rewards (N,)
    (1 on the last frame of a successful episode), next features / the learner's action there, done (N,)."""

    x: np.ndarray
    a: np.ndarray
    r: np.ndarray
    x_next: np.ndarray
    a_next: np.ndarray
    done: np.ndarray


def train_twin_q(
    data: Transitions, settings: GateNetSettings, *, gamma: float, polyak: float, seed: int
) -> TwinQ:
    """Fit a `TwinQ` by TD on `data`: target r + γ(1 − done)·min Q_targ(s', π(s')), Polyak-averaged target net."""
    settings.validate()
    gen = torch.Generator().manual_seed(int(seed))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        q = TwinQ(data.x.shape[1], data.a.shape[1], list(settings.hidden))
    q.norm.fit(np.concatenate([data.x, data.a], axis=1))
    target = TwinQ(data.x.shape[1], data.a.shape[1], list(settings.hidden))
    target.load_state_dict(q.state_dict())
    for p in target.parameters():
        p.requires_grad_(False)
    x, a, r, xn, an, done = (_tensor(v) for v in (data.x, data.a, data.r, data.x_next, data.a_next, data.done))
    opt = torch.optim.Adam(q.parameters(), lr=settings.lr)
    with _one_thread():
        _td_steps(q, target, opt, (x, a, r, xn, an, done), settings, gamma, polyak, gen)
    return q.eval()


def _td_steps(q, target, opt, data, settings, gamma, polyak, gen) -> None:
    x, a, r, xn, an, done = data
    for _ in range(settings.steps):
        idx = torch.randint(len(x), (min(settings.batch_size, len(x)),), generator=gen)
        with torch.no_grad():
            y = r[idx] + gamma * (1 - done[idx]) * target(xn[idx], an[idx])
        q1, q2 = q.heads(x[idx], a[idx])
        loss = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            for p, pt in zip(q.parameters(), target.parameters(), strict=True):
                pt.mul_(polyak).add_((1 - polyak) * p)


def predict(model: nn.Module, *inputs: np.ndarray) -> np.ndarray:
    """The model's output on numpy inputs, as float64 numpy (no gradients)."""
    with torch.inference_mode():
        return model(*(_tensor(v) for v in inputs)).double().numpy()
