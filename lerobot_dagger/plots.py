"""Run plots from `metrics.jsonl`: label efficiency and expert burden per round, several runs on one figure.

`metrics.jsonl` (written by the DAgger loop) holds one JSON object per round with at least
`run`, `strategy`, `round`, `success_rate`, `success_ci_low`, `success_ci_high`, `cumulative_expert_labels`,
`expert_time_steps` and `interventions` (see the loop for the full list). Rates are fractions in [0, 1];
label / step counts are frames.

The figure (PNG, 5 panels side by side):
1. success rate with its confidence interval (shaded) vs cumulative expert labels, one line per run/strategy;
2. success rate vs cumulative expert cost (`config.CostSettings`: a state query 1, a trajectory frame C);
3. success rate vs cumulative context switches (the operator's burden the gated strategies cut);
4. expert time (frames the expert was in control) per round;
5. interventions (expert / human takeovers) per round; for gated strategies, the fraction of steps their learned
   gate gave the expert is written above each bar.

`plot_runs(metrics_paths, out_png)` is the library call (the loop calls it after each round);
`lerobot-dagger plot RUN_DIR` redraws the run's own `RUN_DIR/success_vs_labels.png`; `lerobot-dagger plot RUN_DIR
RUN_DIR ... --out plot.png` draws several runs on one figure. A panel with nothing to show says so.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lerobot_dagger.errors import MetricsError

METRICS_FILE = "metrics.jsonl"
#: A run's figure, in its folder: the loop redraws it after every round, `plot RUN_DIR` redraws the same file.
RUN_FIGURE = "success_vs_labels.png"
REQUIRED = ("strategy", "round", "success_rate", "cumulative_expert_labels")


def read_metrics(path: Path | str) -> list[dict[str, Any]]:
    """Rows of a `metrics.jsonl` (a file, or a run directory holding one), sorted by round.

    Raises:
        MetricsError: the file is missing, empty, has a line that is not JSON, or rows without the `REQUIRED`
            fields (the message names the file, line and missing fields). A MetricsError is a ValueError.
    """
    path = Path(path)
    if path.is_dir():
        path = path / METRICS_FILE
    if not path.is_file():
        raise MetricsError(f"no metrics file at {str(path)!r}")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise MetricsError(f"{path}:{n}: not JSON ({exc.msg})") from exc
        missing = [k for k in REQUIRED if k not in row]
        if missing:
            raise MetricsError(f"{path}:{n}: row lacks {', '.join(missing)} (has {', '.join(sorted(row))})")
        rows.append(row)
    if not rows:
        raise MetricsError(f"{path} holds no rounds")
    return sorted(rows, key=lambda r: int(r["round"]))


def _series_label(rows: list[dict[str, Any]], path: Path) -> str:
    run = rows[0].get("run") or (path.parent.name if path.name == METRICS_FILE else path.stem)
    strategy = rows[0]["strategy"]
    return f"{run} ({strategy})" if strategy and strategy not in str(run) else str(run)


def empty_panels(rows: list[dict[str, Any]]) -> dict[str, str]:
    """Panels with nothing to show for these metrics rows → what the panel says instead ("cost", "switches",
    "expert_time", "interventions")."""
    checks = {
        "cost": ("no expert cost in these metrics", not all("cumulative_expert_cost" in r for r in rows)),
        "switches": ("no context switches in these runs", not any(r.get("context_switches") for r in rows)),
        "expert_time": ("the expert was never in control", not any(r.get("expert_time_steps") for r in rows)),
        "interventions": ("no interventions in these runs (β-DAgger mixes actions, it does not intervene)",
                          not any(r.get("interventions") for r in rows)),
    }
    return {name: text for name, (text, nothing) in checks.items() if nothing}


def plot_series(metrics_paths: Sequence[Path | str]) -> list[tuple[str, list[dict[str, Any]]]]:
    """(legend label, rows by round) per series: one per run and strategy of each metrics file (a re-evaluation
    file holds several runs; two runs of one strategy type with other options stay two series)."""
    if not metrics_paths:
        raise MetricsError("no metrics files given")
    series = []
    for p in map(Path, metrics_paths):
        by_run: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for r in read_metrics(p):
            by_run.setdefault((str(r.get("run", "")), str(r["strategy"])), []).append(r)
        series += [(_series_label(group, p if p.is_file() else p / METRICS_FILE), group) for group in by_run.values()]
    return series


def plot_runs(metrics_paths: Sequence[Path | str], out_png: Path | str, *, title: str | None = None) -> Path:
    """Plot one or several runs' metrics on one figure and write it as a PNG.

    Args:
        metrics_paths: `metrics.jsonl` files or run directories holding one. Rows of one file with several
            runs or strategies are split into one series per run and strategy.
        out_png: output path (parent directories are created).
        title: figure title (default: "DAgger runs").

    Returns:
        `out_png` as a Path.

    Raises:
        MetricsError: no paths given, or a metrics file that `read_metrics` rejects.
    """
    import matplotlib

    matplotlib.use("Agg")  # headless, no display needed; must precede pyplot import
    import matplotlib.pyplot as plt

    series = plot_series(metrics_paths)
    fig, (ax_s, ax_k, ax_c, ax_t, ax_i) = plt.subplots(1, 5, figsize=(26, 4.8), constrained_layout=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    n = len(series)
    width = 0.8 / max(n, 1)
    for k, (label, rows) in enumerate(series):
        c = colors[k % len(colors)]
        x = [float(r["cumulative_expert_labels"]) for r in rows]
        y = [float(r["success_rate"]) for r in rows]
        lo = [float(r.get("success_ci_low", math.nan)) for r in rows]
        hi = [float(r.get("success_ci_high", math.nan)) for r in rows]
        ax_s.plot(x, y, "o-", color=c, label=label)
        if not all(math.isnan(v) for v in lo + hi):
            ax_s.fill_between(x, lo, hi, color=c, alpha=0.18, linewidth=0)
        if all("cumulative_expert_cost" in r for r in rows):
            ax_k.plot([float(r["cumulative_expert_cost"]) for r in rows], y, "o-", color=c, label=label)
        switches = [float(r.get("context_switches", 0)) for r in rows]
        ax_c.plot([sum(switches[: i + 1]) for i in range(len(rows))], y, "o-", color=c, label=label)
        rounds = [int(r["round"]) for r in rows]
        offs = [rd + (k - (n - 1) / 2) * width for rd in rounds]
        ax_t.bar(offs, [float(r.get("expert_time_steps", 0)) for r in rows], width=width, color=c, label=label)
        heights = [float(r.get("interventions", 0)) for r in rows]
        ax_i.bar(offs, heights, width=width, color=c, label=label)
        for off, h, r in zip(offs, heights, rows, strict=True):
            if "gate_fraction_gated" in r:
                ax_i.annotate(f"{r['gate_fraction_gated']:.0%}", (off, h), ha="center", va="bottom", fontsize=7)
    ax_s.set(xlabel="cumulative expert labels (frames)", ylabel="success rate", ylim=(-0.02, 1.02),
             title="Success vs expert labels (shaded: CI)")
    ax_k.set(xlabel="cumulative expert cost (state queries)", ylabel="success rate", ylim=(-0.02, 1.02),
             title="Success vs expert cost")
    ax_c.set(xlabel="cumulative context switches", ylabel="success rate", ylim=(-0.02, 1.02),
             title="Success vs context switches")
    ax_t.set(xlabel="round", ylabel="expert time (frames)", title="Expert time per round")
    ax_i.set(xlabel="round", ylabel="interventions", title="Interventions per round (% steps gated)")
    for ax in (ax_t, ax_i):
        ax.xaxis.get_major_locator().set_params(integer=True)
    empty = empty_panels([r for _, rows in series for r in rows])
    for name, ax in {"cost": ax_k, "switches": ax_c, "expert_time": ax_t, "interventions": ax_i}.items():
        if name in empty:  # said, instead of an empty panel with a default (negative) axis
            ax.text(0.5, 0.5, empty[name], transform=ax.transAxes, ha="center", va="center", fontsize=9, wrap=True)
            ax.set_ylim(0, 1)
        elif ax in (ax_t, ax_i):
            ax.set_ylim(bottom=0)
    for ax in (ax_s, ax_k, ax_c, ax_t, ax_i):
        ax.grid(alpha=0.3)
    ax_s.legend(fontsize="small", loc="best")
    fig.suptitle(title or "DAgger runs")
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def main() -> int:
    """`lerobot-dagger plot RUN_DIR` / `lerobot-dagger plot RUN_DIR RUN_DIR ... --out plot.png`."""
    import argparse

    parser = argparse.ArgumentParser(
        prog=sys.argv[0],
        description="Plot success (with CI) vs cumulative expert labels, expert time and interventions per "
        "round from RUN_DIR/metrics.jsonl; several runs go on one figure.",
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (or metrics.jsonl files)")
    parser.add_argument("--out", type=Path, default=None, help="output PNG (default for one run: its own "
                        f"RUN_DIR/{RUN_FIGURE}, redrawn; required for several)")
    parser.add_argument("--title", default=None, help="figure title (default: 'DAgger runs')")
    args = parser.parse_args()
    out = args.out
    if out is None:
        if len(args.runs) > 1:
            parser.error("--out is required with several runs (one figure for all of them)")
        first = args.runs[0]
        out = (first if first.is_dir() else first.parent) / RUN_FIGURE
    try:
        plot_runs(args.runs, out, title=args.title)
    except MetricsError as exc:
        print(f"lerobot-dagger plot: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0
