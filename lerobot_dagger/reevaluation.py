"""Re-evaluation of a finished run's round checkpoints on more held-out seeds (the benchmarks' and the study's numbers).

A run evaluates each round on its own `eval.episodes` (a few dozen on CPU); comparisons between strategies need every
round's checkpoint on the same, larger set of held-out seeds (`evaluate.eval_seeds(seed, n)`: one set per seed,
whatever the strategy). The evaluations are cached in the run's folder, one line per checkpoint appended as each
finishes, so a killed benchmark keeps what it evaluated, a rerun evaluates only what is missing, and the cache goes
with the run when the run is deleted. A run whose round 0 was copied from another (`round0_from`) takes that round's
evaluation from its source (evaluated and cached there once) while its checkpoint's weights are the source's bytes, so
forks of one shared round 0 evaluate it once between them.
"""

from __future__ import annotations

import filecmp
import json
from pathlib import Path

from lerobot_dagger.config import EvalSettings, SceneSettings
from lerobot_dagger.evaluate import evaluate
from lerobot_dagger.loop import read_progress, saved_config


def reevaluation_cache(run_dir: Path, episodes: int) -> Path:
    """`<run_dir>/reeval_<episodes>.jsonl`: one `{"checkpoint": path, **EvalResult.as_dict()}` line per checkpoint."""
    return Path(run_dir) / f"reeval_{episodes}.jsonl"


def reevaluate_run(run_dir: Path, scene: SceneSettings, settings: EvalSettings, *, seed: int) -> list[dict]:
    """Every completed round of the run in `run_dir`, in round order: its metrics row (`metrics.jsonl`) with the
    success fields of its checkpoint evaluated on `settings.episodes` held-out seeds of `seed`
    (`EvalResult.as_dict()`, Wilson 95% intervals) in place of the run's own, and `checkpoint`.

    `scene` is the run's (the task and episode length the policy is judged on); `settings.num_envs` changes only
    the speed (episodes depend on their seed alone)."""
    done = _evaluations(Path(run_dir), scene, settings, seed)
    checkpoints = read_progress(Path(run_dir))["checkpoints"]
    metrics = map(json.loads, (Path(run_dir) / "metrics.jsonl").read_text().splitlines())
    return [m | done[checkpoints[str(m["round"])]] for m in sorted(metrics, key=lambda m: m["round"])]


def _evaluations(run_dir: Path, scene: SceneSettings, settings: EvalSettings, seed: int) -> dict[str, dict]:
    """`{checkpoint: {"checkpoint": ..., **EvalResult.as_dict()}}` for every completed round of the run, read from
    its cache, the missing ones evaluated (a forked round 0 taken from its source, `_forked_round0_row`) and
    appended to it in round order."""
    cache = reevaluation_cache(run_dir, settings.episodes)
    done = {r["checkpoint"]: r for r in map(json.loads, cache.read_text().splitlines())} if cache.exists() else {}
    progress = read_progress(run_dir)
    for r in sorted(progress["completed_rounds"]):
        checkpoint = progress["checkpoints"][str(r)]
        if checkpoint not in done:
            row = _forked_round0_row(run_dir, checkpoint, scene, settings, seed) if r == 0 else None
            if row is None:
                row = evaluate(checkpoint, scene, settings, seed=seed, progress=False).as_dict()
            done[checkpoint] = {"checkpoint": checkpoint, **row}
            with cache.open("a") as f:
                f.write(json.dumps(done[checkpoint]) + "\n")
    return done


def _forked_round0_row(run_dir: Path, checkpoint: str, scene: SceneSettings, settings: EvalSettings,
                       seed: int) -> dict | None:
    """The success fields of the source run's round 0 (evaluated and cached in the source if missing) for a run
    forked from it (`round0_from` in its config.json), or None: no source, or `checkpoint`'s weights and
    normalization stats (its `.safetensors` files) are not byte-identical to the source's."""
    config = run_dir / "config.json"
    source = saved_config(config).get("round0_from") if config.exists() else None
    if not source or not (Path(source) / "progress.json").exists():
        return None
    source_key = read_progress(Path(source))["checkpoints"]["0"]
    source_checkpoint = Path(source_key)
    files = sorted(p.relative_to(checkpoint) for p in Path(checkpoint).rglob("*.safetensors"))
    if not files or files != sorted(p.relative_to(source_checkpoint) for p in source_checkpoint.rglob("*.safetensors")):
        return None
    if not all(filecmp.cmp(Path(checkpoint) / f, source_checkpoint / f, shallow=False) for f in files):
        return None
    row = _evaluations(Path(source), scene, settings, seed)[source_key]
    return {k: v for k, v in row.items() if k != "checkpoint"}
