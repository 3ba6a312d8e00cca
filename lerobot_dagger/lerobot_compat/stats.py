"""Episode statistics, vectorised, bit-identical to LeRobot 0.6.1's `compute_episode_stats` (non-image features).

LeRobot computes each feature's stats separately with a 5000-bin histogram per dimension for the quantiles
(`RunningQuantileStats`); `episode_stats` does all features of one dtype at once and finds each sample's bin
arithmetically. Tested equal to LeRobot's output, value for value.
"""

from __future__ import annotations

import numpy as np

_NUM_QUANTILE_BINS = 5000  # RunningQuantileStats' default


def _linspace_at(start: np.ndarray, stop: np.ndarray, j: np.ndarray, num: int) -> np.ndarray:
    """`np.linspace(start[d], stop[d], num)[j[..., d]]` per dimension d, without building the (d, num) array.

    Follows numpy 2's linspace arithmetic exactly (per scalar call: `j * step + start`, or `j / div * delta + start`
    when the step underflows to 0, and `stop` at `j == num - 1`), in the dtype of `start`.
    """
    dt = start.dtype
    div = num - 1
    delta = np.subtract(stop, start, dtype=dt)
    step = delta / div
    jf = j.astype(dt)
    with np.errstate(all="ignore"):
        out = np.where(step == 0, (jf / dt.type(div)) * delta + start, jf * step + start)
    return np.where(j == div, stop, out).astype(dt, copy=False)


def _group_stats(items: list[tuple[str, np.ndarray]], quantiles: list[float], scalar: bool) -> dict | None:
    """LeRobot's `get_feature_stats(arr, axis=0, keepdims=arr.ndim == 1)` (N >= 2) for several features at once.

    `items`: (key, batch) with batch the (N, d) array RunningQuantileStats sees, all of one dtype and all with d > 1
    or all with d == 1 (`scalar`). Means are reduced in the layout numpy reduces LeRobot's per-feature arrays in
    (so the float sums are the same: row-sequential for d > 1, pairwise over contiguous columns for d == 1); min /
    max / std
    and the 5000-bin histogram quantiles are elementwise per dimension: each sample's bin is found arithmetically,
    then corrected against the exact linspace edges, and the quantile bins are read from the sorted bin indices
    instead of per-dimension `np.histogram` + `cumsum` + `searchsorted`.
    """
    nb = _NUM_QUANTILE_BINS
    n = items[0][1].shape[0]
    widths = [b.shape[1] for _, b in items]
    batch = items[0][1] if len(items) == 1 else np.concatenate([b for _, b in items], axis=1)
    d = batch.shape[1]
    # (min / max too: which of 0.0 / -0.0 wins depends on the order)
    if scalar and d > 1:  # d == 1 features: numpy reduces an (N, 1) array as a contiguous run, as rows of (d, N)
        cols = np.ascontiguousarray(batch.T)
        mean, mos = np.mean(cols, axis=1), np.mean(cols**2, axis=1)
        mn, mx = np.min(cols, axis=1), np.max(cols, axis=1)
    else:
        mean, mos = np.mean(batch, axis=0), np.mean(batch**2, axis=0)
        mn, mx = np.min(batch, axis=0), np.max(batch, axis=0)
    mean += (mean - mean) * (n / n)  # RunningQuantileStats.update's running-mean step (same values recomputed)
    mos += (mos - mos) * (n / n)
    lo, hi = mn - 1e-10, mx + 1e-10  # np.linspace(min - 1e-10, max + 1e-10, nb + 1) per dimension
    # Bin of each sample: np.histogram's rule e[i] <= x < e[i+1] (last bin closed); x outside [e[0], e[nb]] dropped.
    with np.errstate(all="ignore"):
        lo64, hi64 = lo.astype(np.float64), hi.astype(np.float64)
        est = np.floor((batch.astype(np.float64) - lo64) / (hi64 - lo64) * nb)
    est = np.clip(np.nan_to_num(est, nan=nb - 1, posinf=nb - 1, neginf=0), 0, nb - 1).astype(np.intp)
    for _ in range(16):
        low = batch < _linspace_at(lo, hi, est, nb + 1)
        high = (est < nb - 1) & (batch >= _linspace_at(lo, hi, est + 1, nb + 1))
        if not (low.any() or high.any()):
            break
        est = np.clip(est - low + high, 0, nb - 1)
    else:  # pragma: no cover  (never seen; keep LeRobot's answer rather than a wrong one)
        return None
    valid = (batch >= lo) & (batch <= hi)
    nan_dims = np.isnan(mn)  # NaN edges: np.histogram puts exactly the NaN samples into the last bin
    if nan_dims.any():
        isnan = np.isnan(batch)
        valid = np.where(nan_dims, isnan, valid)
        est = np.where(nan_dims & isnan, nb - 1, est)
    s = np.sort(np.where(valid, est, nb + 1), axis=0)  # sorted bin indices, dropped samples last
    m = valid.sum(axis=0)
    rows = np.arange(d)
    std = np.sqrt(np.maximum(0, mos - mean**2))
    qs = {}
    for q in quantiles:
        target = q * n
        k = int(np.ceil(target))
        # searchsorted(cumsum(hist), target): the first bin whose cumulative count reaches k = the k-th smallest bin
        idx = np.zeros(d, np.intp) if k <= 0 else np.where(k <= m, s[min(k, n) - 1, rows], nb)
        i0 = np.minimum(idx, nb - 1)
        cb = (s < idx).sum(axis=0).astype(np.float64)  # cumsum[idx - 1]
        cib = (s == idx).sum(axis=0).astype(np.float64)  # cumsum[idx] - cumsum[idx - 1]
        e_i, e_n = _linspace_at(lo, hi, i0, nb + 1), _linspace_at(lo, hi, i0 + 1, nb + 1)
        with np.errstate(all="ignore"):
            interp = e_i.astype(np.float64) + ((target - cb) / cib) * (e_n - e_i).astype(np.float64)
        at_start, at_end = idx == 0, idx >= nb
        plain = at_start | at_end | (cib == 0)
        qs[f"q{int(q * 100):02d}"] = (np.where(at_start, lo, np.where(at_end, hi, e_i)), plain, interp)
    out, off = {}, 0
    for (key, _), w in zip(items, widths, strict=True):
        sl = slice(off, off + w)
        off += w
        st = {
            "min": mn[sl].copy(),
            "max": mx[sl].copy(),
            "mean": mean[sl].copy(),
            "std": std[sl].copy(),
            "count": np.array([n]),
        }
        for name, (plain_v, plain, interp) in qs.items():
            res = np.where(plain[sl], plain_v[sl].astype(np.float64), interp[sl])
            # np.array() of the per-dimension scalars: edge dtype if no dimension interpolated, else float64
            st[name] = res.astype(lo.dtype) if plain[sl].all() else res
        out[key] = st
    return out


def episode_stats(data: dict[str, np.ndarray], features: dict[str, dict]) -> dict[str, dict[str, np.ndarray]]:
    """Per-episode stats of numeric columns, equal (values, dtypes, shapes, key order) to LeRobot 0.6.1's
    `compute_episode_stats(data, features)`, ~10x faster; image / video columns are not supported here.

    `data`: key -> (N,) or (N, d) array, as LeRobot's episode buffer holds them (shape-(1,) features as (N,)).
    """
    from lerobot.datasets.compute_stats import DEFAULT_QUANTILES, compute_episode_stats, get_feature_stats

    if any(features[k]["dtype"] in ("image", "video") for k in data):
        raise ValueError("episode_stats handles numeric features only")
    keys = [k for k in data if features[k]["dtype"] not in ("string", "language")]
    if not keys or len(data[keys[0]]) < 2:
        return compute_episode_stats(data, features)
    groups: dict[tuple, list] = {}
    out: dict[str, dict] = {}
    for k in keys:
        arr = np.asarray(data[k])
        if arr.ndim > 2:
            out[k] = get_feature_stats(arr, axis=0, keepdims=False, quantile_list=DEFAULT_QUANTILES)
            continue
        batch = arr.reshape(-1, 1) if arr.ndim == 1 else arr
        batch = batch.astype(np.result_type(batch.dtype, np.float32), copy=False)
        groups.setdefault((batch.dtype, batch.shape[1] == 1), []).append((k, batch))
    for (_, scalar), items in groups.items():
        res = _group_stats(items, DEFAULT_QUANTILES, scalar)
        for k, _b in items:
            one_d = np.asarray(data[k]).ndim == 1
            if res is None:
                out[k] = get_feature_stats(np.asarray(data[k]), axis=0, keepdims=one_d, quantile_list=DEFAULT_QUANTILES)
            else:
                out[k] = {name: (v if name == "count" or not one_d else v.reshape(1)) for name, v in res[k].items()}
    return {k: out[k] for k in keys}
