"""Fits shared by the gated strategies: the discrepancy classifier (SafeDAgger / LazyDAgger) and ThriftyDAgger's Q."""

from __future__ import annotations

import numpy as np

from lerobot_dagger.gating.frames import FrameSet
from lerobot_dagger.gating.networks import GateNetSettings, Transitions, predict, train_classifier, train_twin_q
from lerobot_dagger.gating.thresholds import accuracy, auroc, upper_quantile


def split_episodes(frames: FrameSet, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) row masks holding out `val_fraction` of the episodes (at least one, if > 0 and > 1 ep)."""
    episodes = np.unique(frames.episode)
    n_val = int(round(val_fraction * len(episodes)))
    if val_fraction > 0 and len(episodes) > 1:
        n_val = min(max(n_val, 1), len(episodes) - 1)
    else:
        n_val = 0
    val_eps = np.random.default_rng(seed).choice(episodes, size=n_val, replace=False)
    val = np.isin(frames.episode, val_eps)
    return ~val, val


def fit_discrepancy_classifier(
    frames: FrameSet, unsafe_fraction: float, settings: GateNetSettings, *, seed: int, tau: float | None = None
):
    """(classifier, τ, metrics): τ (unless given) puts `unsafe_fraction` of the labelled frames' discrepancies
    above it; the classifier predicts discrepancy > τ from the state features (trained on the training episodes;
    accuracy at p > 0.5 and AUROC on the held-out ones)."""
    labeled = frames.labeled
    d = frames.discrepancy
    tau = upper_quantile(d[labeled], unsafe_fraction) if tau is None else float(tau)
    unsafe = d > tau
    train, val = split_episodes(frames, settings.val_fraction, seed)
    train, val = train & labeled, val & labeled
    clf = train_classifier(frames.features[train], unsafe[train], settings, seed=seed)
    metrics = {"frames": int(labeled.sum()), "unsafe_fraction": float(unsafe[labeled].mean()),
               "train_accuracy": accuracy(predict(clf, frames.features[train]) > 0.5, unsafe[train])}
    if val.any():
        p = predict(clf, frames.features[val])
        metrics |= {"val_frames": int(val.sum()), "val_accuracy": accuracy(p > 0.5, unsafe[val]),
                    "val_auroc": auroc(p, unsafe[val])}
    return clf, tau, metrics


def fit_success_q(frames: FrameSet, settings: GateNetSettings, *, gamma: float, polyak: float, seed: int):
    """(twin Q, risk (N,) = 1 − Q(s, π(s)) on the frames, metrics): ThriftyDAgger's success estimate, TD on the
    episodes (executed actions, reward 1 on the last frame of a successful episode, π(s') the new policy's)."""
    nxt = frames.next_rows()
    data = Transitions(
        x=frames.features, a=np.nan_to_num(frames.executed).astype(np.float32),
        r=(frames.last & frames.success).astype(np.float32), x_next=frames.features[nxt],
        a_next=frames.proposal[nxt].astype(np.float32), done=frames.last.astype(np.float32),
    )
    q = train_twin_q(data, settings, gamma=gamma, polyak=polyak, seed=seed)
    risk = 1.0 - predict(q, frames.features, frames.proposal.astype(np.float32))
    ep_success = frames.success[frames.last]
    first = np.r_[True, frames.last[:-1]]
    metrics = {"frames": len(frames), "episodes": int(frames.last.sum()), "success_fraction": float(ep_success.mean()),
               "risk_auroc_failure": auroc(risk[first], ~frames.success[first])}
    return q, risk, metrics
