"""A round's gate, saved next to its policy checkpoint: thresholds, fit metrics and the gate networks.

Layout of a gate folder (`train/round_XX/gate/`)::

    gate.json          strategy type, feature keys, thresholds in force, the fit's metrics, network specs
    gate.safetensors   the networks' weights, keys "<net name>.<param>" (absent when the gate has no network)

`bundle_hash(path)` is the content hash recorded with every episode collected under the gate.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from torch import nn

from lerobot_dagger.errors import CheckpointNotFoundError
from lerobot_dagger.gating.networks import build

GATE_JSON = "gate.json"
GATE_WEIGHTS = "gate.safetensors"


@dataclass
class GateBundle:
    """What a gated strategy needs at collection time besides the policy.

    Attributes:
        strategy: the strategy type that fit it (a bundle is refused by any other).
        feature_keys: observation keys concatenated (in this order) into the networks' input vector.
        thresholds: name → value, fit from data (e.g. {"tau": 0.21, "chi": 0.004}).
        metrics: the fit's numbers (frames, positive fraction, validation accuracy / AUROC, ...).
        nets: name → trained network (`networks.DiscrepancyClassifier` / `networks.TwinQ`).
        members: for an ensemble doubt, the other members' checkpoints.
        folds: with cross-fitting, the fold policies' checkpoints (fold k's not trained on fold k; the next
            round's warm-start from them).

    Checkpoints are saved relative to the gate folder; `load` makes them absolute again.
    """

    strategy: str
    feature_keys: list[str]
    thresholds: dict[str, float]
    metrics: dict = field(default_factory=dict)
    nets: dict[str, nn.Module] = field(default_factory=dict)
    members: list[str] = field(default_factory=list)
    folds: list[str] = field(default_factory=list)

    def save(self, folder: str | Path) -> Path:
        """Write the bundle to `folder` (replaced whole: written beside it, then renamed into place)."""
        from safetensors.torch import save_file

        folder = Path(folder)
        tmp = folder.with_name(folder.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        meta = {"strategy": self.strategy, "feature_keys": self.feature_keys, "thresholds": self.thresholds,
                "metrics": self.metrics, "nets": {name: net.spec for name, net in self.nets.items()},
                **{name: [os.path.relpath(Path(c).resolve(), folder.resolve()) for c in getattr(self, name)]
                   for name in ("members", "folds")}}
        (tmp / GATE_JSON).write_text(json.dumps(meta, indent=2, sort_keys=True))
        if self.nets:
            tensors = {f"{name}.{k}": v.contiguous() for name, net in self.nets.items()
                       for k, v in net.state_dict().items()}
            save_file(tensors, str(tmp / GATE_WEIGHTS))
        if folder.exists():
            shutil.rmtree(folder)
        tmp.rename(folder)
        return folder

    @classmethod
    def load(cls, folder: str | Path, strategy: str | None = None) -> GateBundle:
        """The bundle saved in `folder`; with `strategy`, refuse a bundle another strategy fit."""
        from safetensors.torch import load_file

        folder = Path(folder)
        if not (folder / GATE_JSON).is_file():
            raise CheckpointNotFoundError(f"no gate at {folder} (missing {GATE_JSON})")
        meta = json.loads((folder / GATE_JSON).read_text())
        if strategy is not None and meta["strategy"] != strategy:
            raise CheckpointNotFoundError(f"the gate at {folder} was fit by {meta['strategy']!r}, not {strategy!r}")
        nets = {}
        if meta["nets"]:
            tensors = load_file(str(folder / GATE_WEIGHTS))
            for name, spec in meta["nets"].items():
                net = build(spec)
                prefix = name + "."
                net.load_state_dict({k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)})
                nets[name] = net.eval()
        members, folds = ([str((folder / c).resolve()) for c in meta.get(name, [])] for name in ("members", "folds"))
        return cls(meta["strategy"], meta["feature_keys"], meta["thresholds"], meta["metrics"], nets, members, folds)


def bundle_hash(folder: str | Path) -> str:
    """Content hash "sha256:<hex>" of a gate folder (its gate.json and weights)."""
    h = hashlib.sha256()
    for name in (GATE_JSON, GATE_WEIGHTS):
        path = Path(folder) / name
        if path.is_file():
            h.update(name.encode())
            h.update(path.read_bytes())
    return "sha256:" + h.hexdigest()
