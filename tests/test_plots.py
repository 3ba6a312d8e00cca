"""Run plots from metrics.jsonl: real PNG files written by matplotlib, and clear errors on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


def _write_run(run_dir: Path, strategy: str, rounds: int = 4, labels_per_round: int = 500) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    lines = []
    for r in range(rounds):
        sr = min(1.0, 0.2 + 0.2 * r)
        lines.append(json.dumps({
            "run": run_dir.name, "strategy": strategy, "round": r, "success_rate": sr,
            "success_ci_low": max(0.0, sr - 0.15), "success_ci_high": min(1.0, sr + 0.15), "n_eval_episodes": 20,
            "cumulative_expert_labels": labels_per_round * (r + 1), "expert_labels": labels_per_round,
            "expert_time_steps": 400 - 50 * r, "interventions": 10 - 2 * r, "context_switches": 20 - 4 * r,
            "episodes": 10, "frames": 4000, "train_steps": 1000, "train_seconds": 12.5,
        }))
    (run_dir / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    return run_dir


def _check_png(path: Path) -> None:
    from PIL import Image

    assert path.stat().st_size > 0
    with Image.open(path) as im:
        assert im.format == "PNG"
        assert im.size == (2600, 480)  # figsize (26, 4.8) at 100 dpi, five panels: matplotlib made it
        assert im.info.get("Software", "").startswith("Matplotlib")


def test_plot_runs_library(tmp_path):
    from lerobot_dagger.plots import plot_runs

    a = _write_run(tmp_path / "run_a", "dagger")
    b = _write_run(tmp_path / "run_b", "hg_dagger", labels_per_round=200)
    out = plot_runs([a / "metrics.jsonl", b], tmp_path / "figs" / "cmp.png")
    assert out == tmp_path / "figs" / "cmp.png"
    _check_png(out)


def test_one_file_with_two_runs_of_one_strategy_gives_two_series(tmp_path):
    from lerobot_dagger.plots import plot_series

    a = _write_run(tmp_path / "lq-doubt", "lazy_dagger_query")
    b = _write_run(tmp_path / "lq-random", "lazy_dagger_query")
    joined = tmp_path / "reeval.jsonl"
    joined.write_text((a / "metrics.jsonl").read_text() + (b / "metrics.jsonl").read_text())
    series = plot_series([joined])
    assert [(label, len(rows)) for label, rows in series] == [
        ("lq-doubt (lazy_dagger_query)", 4), ("lq-random (lazy_dagger_query)", 4)]


def test_plot_cli_writes_png(tmp_path):
    from lerobot_dagger.cli import main

    a = _write_run(tmp_path / "run_a", "dagger")
    b = _write_run(tmp_path / "run_b", "ensemble_dagger")
    assert main(["plot", str(a), str(b), "--out", str(tmp_path / "p.png")]) == 0
    _check_png(tmp_path / "p.png")
    # One run without --out: the run's own figure, redrawn under the loop's name (no second copy).
    assert main(["plot", str(a)]) == 0
    _check_png(a / "success_vs_labels.png")
    assert sorted(p.name for p in a.iterdir()) == ["metrics.jsonl", "success_vs_labels.png"]
    with pytest.raises(SystemExit):  # several runs need --out
        main(["plot", str(a), str(b)])


def test_panels_with_nothing_to_show_say_so(tmp_path):
    from lerobot_dagger.plots import empty_panels, plot_runs, read_metrics

    run = _write_run(tmp_path / "beta", "dagger")
    rows = [r | {"interventions": 0, "context_switches": 0} for r in read_metrics(run)]
    assert set(empty_panels(rows)) == {"cost", "switches", "interventions"}
    assert "β-DAgger" in empty_panels(rows)["interventions"]
    assert empty_panels(read_metrics(run)).keys() == {"cost"}
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    _check_png(plot_runs([run], tmp_path / "beta.png"))


def test_plot_bad_input(tmp_path, capsys):
    from lerobot_dagger.cli import main
    from lerobot_dagger.errors import MetricsError
    from lerobot_dagger.plots import plot_runs, read_metrics

    assert main(["plot", str(tmp_path / "missing"), "--out", str(tmp_path / "x.png")]) == 2
    assert "no metrics file at" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "metrics.jsonl").write_text('{"strategy": "dagger", "round": 0}\n')
    with pytest.raises(MetricsError, match=r"metrics.jsonl:1: row lacks success_rate, cumulative_expert_labels"):
        read_metrics(bad)
    (bad / "metrics.jsonl").write_text("not json\n")
    with pytest.raises(MetricsError, match="not JSON"):
        plot_runs([bad], tmp_path / "y.png")
