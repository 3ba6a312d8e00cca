"""DAgger family vs behaviour cloning per expert label, on one preset, side by side.

Runs `lerobot-dagger run` once per strategy with the same preset, seeds, policy and training budget (a strategy
other than the preset's own gets its config class's defaults, e.g. `dagger`: constant β = 0.5, or the options
given as `name:field=value,field=value`, each run in `<out>/name-field=value-...`; round 0 does not depend on the
strategy, so it runs once, in `<out>/round0`, and every strategy's run starts from a copy of it (`round0_from`;
`--own_round0` runs it per strategy instead); `bc` then records more demonstrations per round, the others collect
corrections), then prints per round: cumulative expert labels and held-out success with its Wilson 95%
interval, and writes one comparison plot.

With `--reeval N`, every round's checkpoint of every strategy is evaluated again on N held-out seeds
(`eval_seeds(seed, N)`, disjoint from all collection seeds; the run's own evaluation used the first
`eval_episodes` of them), printed with Wilson 95% intervals, written to `<out>/reeval_<N>.jsonl` (the runs'
metrics rows with these successes) and plotted as `<out>/dagger_vs_bc_reeval_<N>.png`: 40 episodes give intervals of
about ±15 points, 200 about ±7. Finished runs are not repeated (they resume as complete), nor are re-evaluations
already cached in a run's own `reeval_<N>.jsonl` (`lerobot_dagger.reevaluation`; the shared round 0 is evaluated
once, in `<out>/round0`, for all the runs forked from it), so `--reeval` can follow a comparison already on disk,
and strategies run as separate processes (`--strategies bc` etc., same `--out`) join in `<out>/reeval_<N>.jsonl`:
each process replaces its own runs' rows there and keeps the others' (`merge_rows`); such processes wait for the one
that makes the shared round 0.

Usage:
    python benchmarks/dagger_vs_bc.py --config_path configs/transfer_cube_cpu.yaml \
        --strategies bc hg_dagger dagger lazy_dagger_query:label=frame,fraction=0.1 --out outputs/compare \
        [--threads 1] [--overrides=--rounds=2 ...] \
        [--reeval 200 --reeval_envs 2]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_dagger.dataset_lock import waiting_lock
from lerobot_dagger.loop import load_config, read_progress, run
from lerobot_dagger.strategies import BCConfig, strategy_from_spec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config_path", type=Path, default=Path("configs/transfer_cube_cpu.yaml"))
    parser.add_argument("--strategies", nargs="+", default=["bc", "hg_dagger", "dagger"])
    parser.add_argument("--out", type=Path, default=Path("outputs/compare"))
    parser.add_argument(
        "--overrides",
        action="append",
        default=[],
        help="one extra draccus override per use, e.g. --overrides=--rounds=2 (the = keeps argparse off it)",
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="torch intra-op threads (1 is fastest on a shared 2-core machine)"
    )
    parser.add_argument(
        "--reeval",
        type=int,
        default=0,
        metavar="N",
        help="evaluate every round's checkpoint again on N held-out seeds (0: no)",
    )
    parser.add_argument(
        "--reeval_envs",
        type=int,
        default=1,
        help="processes for the re-evaluation's episodes (results do not depend on it)",
    )
    parser.add_argument(
        "--own_round0",
        action="store_true",
        help="each strategy runs its own round 0 instead of starting from a copy of the shared <out>/round0",
    )
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)

    metrics, configs = [], []
    outs = [args.out / spec.replace(":", "-").replace(",", "-") for spec in args.strategies]
    round0 = None
    if not args.own_round0 and not all((out / "progress.json").exists() for out in outs):
        round0 = shared_round0(args.config_path, args.overrides, args.out / "round0", reeval=args.reeval,
                               reeval_envs=args.reeval_envs)
    for spec, out in zip(args.strategies, outs, strict=True):
        cfg = load_config(args.config_path, [f"--output_dir={out}", *args.overrides])
        cfg.strategy = strategy_from_spec(spec, cfg.strategy)
        cfg.resume = out.exists()
        if round0 is not None and not cfg.resume:
            cfg.round0_from = round0
        run(cfg)
        metrics.append(out / "metrics.jsonl")
        configs.append(cfg)

    from lerobot_dagger.plots import plot_runs

    png = plot_runs(metrics, args.out / "dagger_vs_bc.png", title=f"{args.config_path.name}: success vs expert labels")
    print(
        f"preset {args.config_path} overrides {args.overrides} torch threads {args.threads}; "
        f"eval on held-out seeds, Wilson 95% intervals"
    )
    print(HEADER)
    for path in metrics:
        print_rows([json.loads(line) for line in path.read_text().splitlines()])
    print(f"plot: {png}")
    if args.reeval > 0:
        reevaluate(
            configs,
            args.reeval,
            args.out / f"reeval_{args.reeval}.jsonl",
            num_envs=args.reeval_envs,
            title=f"{args.config_path.name}: success on {args.reeval} held-out seeds vs expert labels",
        )


def shared_round0(config_path: Path, overrides: list[str], out: Path, *, reeval: int = 0, reeval_envs: int = 1) -> Path:
    """Run (or find) round 0 of the preset in `out` (`--rounds=0`, as `bc`: no strategy's gate is fit on it), with
    `reeval` > 0 also its re-evaluation, which every fork then copies instead of repeating; a second process waits
    here (`waiting_lock` beside `out`) until the first has made it, then finds it complete."""
    from lerobot_dagger.config import EvalSettings
    from lerobot_dagger.reevaluation import reevaluate_run

    out.parent.mkdir(parents=True, exist_ok=True)
    with waiting_lock(out):
        if 0 not in read_progress(out)["completed_rounds"]:  # found complete: read only (others may be copying it)
            cfg = load_config(config_path, [f"--output_dir={out}", *overrides])
            cfg.rounds, cfg.resume, cfg.strategy = 0, out.exists(), BCConfig()
            run(cfg)
            if reeval > 0:
                reevaluate_run(out, cfg.scene, EvalSettings(episodes=reeval, num_envs=reeval_envs), seed=cfg.seed)
    return out


HEADER = (f"{'run':<16}{'round':>6}{'labels':>10}{'cost':>10}{'switches':>10}{'gated':>8}{'success':>10}"
          f"{'95% CI':>16}{'wall s':>9}")


def print_rows(rows: list[dict]) -> None:
    """One line per round, named by its run (two runs of one strategy, e.g. with other options, stay apart):
    cumulative expert labels, expert cost (`--cost.*`) and context switches (per run, in row order), the fraction of
    steps a learned gate gave the expert, success and its interval, and the round's wall seconds without its
    evaluation (collection + training + gate fit)."""
    switches: dict[str, int] = {}
    for m in rows:
        run = m["run"]
        switches[run] = switches.get(run, 0) + int(m.get("context_switches", 0))
        gated = f"{m['gate_fraction_gated']:.2f}" if "gate_fraction_gated" in m else "-"
        ci = f"[{m['success_ci_low']:.2f}, {m['success_ci_high']:.2f}]"
        cost = f"{m['cumulative_expert_cost']:.0f}" if "cumulative_expert_cost" in m else "-"
        wall = sum(m.get(k, 0) for k in ("collect_seconds", "train_seconds", "gate_fit_seconds"))
        print(f"{run:<16}{m['round']:>6}{m['cumulative_expert_labels']:>10}{cost:>10}"
              f"{switches[run]:>10}{gated:>8}{m['success_rate']:>10.2f}{ci:>16}{wall:>9.0f}")


def reevaluate(configs, n: int, path: Path, *, title: str, num_envs: int = 1) -> None:
    """Evaluate each round's checkpoint on `n` held-out seeds (`reevaluation.reevaluate_run`: cached in each run's
    `reeval_<n>.jsonl`); write the runs' metrics rows with these success fields (`EvalResult.as_dict()`) to `path`,
    print them and plot them (`<path's folder>/dagger_vs_bc_reeval_<n>.png`)."""
    from lerobot_dagger.config import EvalSettings
    from lerobot_dagger.plots import plot_runs
    from lerobot_dagger.reevaluation import reevaluate_run

    print(f"re-evaluation on eval_seeds(seed, {n}), Wilson 95% intervals")
    print(HEADER)
    settings = EvalSettings(episodes=n, num_envs=num_envs)
    rows = [row for cfg in configs for row in reevaluate_run(cfg.output_dir, cfg.scene, settings, seed=cfg.seed)]
    print_rows(rows)
    kept = merge_rows(path, rows)
    png = plot_runs([path], path.with_name(f"dagger_vs_bc_reeval_{n}.png"), title=title)
    print(f"re-evaluation: {path} ({len(kept)} rows of other runs kept); plot: {png}")


def merge_rows(path: Path, rows: list[dict]) -> list[dict]:
    """Write `rows` to the JSON-lines file `path` in place of the rows of their runs (`run`), keeping the other runs'
    rows first, under `waiting_lock(path)` (processes of other strategies finish at any time); returns the rows
    kept."""
    runs = {r["run"] for r in rows}
    with waiting_lock(path):
        old = [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []
        kept = [r for r in old if r["run"] not in runs]
        path.write_text("".join(json.dumps(r) + "\n" for r in kept + rows))
    return kept


if __name__ == "__main__":
    main()
