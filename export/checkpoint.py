"""Loading official Sparse4Dv3 checkpoints (docs/model.md#key-point-scales-from-the-checkpoint,
docs/model.md#zero-initial-features).

Accepted: an mmcv `.pth` (`{"meta", "state_dict", ...}`), a bare state dict, a `.npz`, or a
dict of numpy arrays / tensors. Key names are the official ones. `depth_branch.*` is
training-only and ignored. `fix_scale` and `instance_feature` come from the checkpoint and
are never re-initialised.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from runtime.errors import MissingFile, Sparse4DError

log = logging.getLogger(__name__)

TRAINING_ONLY_PREFIXES = ("depth_branch.",)


class CheckpointError(Sparse4DError, ValueError):
    """A checkpoint that does not fit the model: the message names the key."""


@dataclass
class LoadReport:
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[str] = field(default_factory=list)  # "key: expected (..), got (..)"
    ignored: list[str] = field(default_factory=list)  # training-only keys
    fix_scale: dict[str, list] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def problems(self) -> list[str]:
        return (
            [f"missing key {k!r}" for k in self.missing]
            + [f"unexpected key {k!r}" for k in self.unexpected]
            + [f"shape mismatch for {m}" for m in self.mismatched]
        )


def read_state_dict(source) -> dict[str, torch.Tensor]:
    """A path (.pth / .pt / .npz) or a mapping -> {key: tensor}."""
    if isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        if not os.path.isfile(path):
            raise MissingFile(f"checkpoint: no such file {path!r}")
        if path.endswith(".npz"):
            try:
                with np.load(path) as z:
                    source = {k: z[k] for k in z.files}
            except Exception as exc:  # noqa: BLE001 - BadZipFile, OSError, pickled members...: re-raised with the path
                raise CheckpointError(
                    f"checkpoint: cannot read {path!r} as an .npz ({exc.__class__.__name__}: "
                    f"{str(exc).splitlines()[0] if str(exc) else ''})"
                ) from exc
        else:
            try:
                source = torch.load(path, map_location="cpu", weights_only=True)
            except Exception as exc:  # noqa: BLE001 - re-raised with the path
                raise CheckpointError(
                    f"checkpoint: cannot read {path!r} as a torch checkpoint ({exc.__class__.__name__}: "
                    f"{str(exc).splitlines()[0] if str(exc) else ''})"
                ) from exc
    if not isinstance(source, dict):
        raise CheckpointError(f"checkpoint: expected a dict or a path, got {type(source).__name__}")
    if "state_dict" in source and isinstance(source["state_dict"], dict):
        source = source["state_dict"]
    out = {}
    for k, v in source.items():
        if isinstance(v, np.ndarray) or np.isscalar(v):
            v = torch.from_numpy(np.asarray(v))
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(f"checkpoint: value of key {k!r} is a {type(v).__name__}, expected a tensor or array")
        out[k] = v
    return out


def read_checkpoint_config(path) -> dict | None:
    """The model config recorded in a checkpoint (`sparse4d-train` writes `config`), or None."""
    path = os.fspath(path)
    if path.endswith(".npz") or not os.path.isfile(path):
        return None
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - read_state_dict reports unreadable files
        return None
    cfg = ckpt.get("config") if isinstance(ckpt, dict) else None
    return cfg if isinstance(cfg, dict) else None


def load_checkpoint(model: nn.Module, path_or_state_dict, strict: bool = True) -> LoadReport:
    """Copy the checkpoint into `model` (a `build_model` result). Returns a LoadReport.

    strict=True raises CheckpointError naming every missing, unexpected or mis-shaped key;
    strict=False loads what fits and logs the rest.
    """
    sd = read_state_dict(path_or_state_dict)
    own = model.state_dict()
    report = LoadReport()
    for k in sd:
        if k.startswith(TRAINING_ONLY_PREFIXES):
            report.ignored.append(k)
        elif k not in own:
            report.unexpected.append(k)
        elif tuple(sd[k].shape) != tuple(own[k].shape):
            report.mismatched.append(f"{k!r}: expected {tuple(own[k].shape)}, got {tuple(sd[k].shape)}")
    report.missing = [k for k in own if k not in sd]
    if strict and not report.ok:
        raise CheckpointError("checkpoint does not match the model: " + "; ".join(report.problems()))
    bad = set(report.unexpected) | {m.split("'")[1] for m in report.mismatched}
    with torch.no_grad():
        for k, v in sd.items():
            if k in own and k not in bad:
                own[k].copy_(v.to(own[k].dtype))
    for k in own:
        if k.endswith("fix_scale") and k in sd:
            report.fix_scale[k] = own[k].tolist()
            log.info("loaded %s = %s", k, own[k].tolist())
    for p in report.problems():
        log.warning("checkpoint: %s", p)
    return report
