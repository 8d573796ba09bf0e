"""Loading DROID-SLAM's ``droid.pth`` and STVO checkpoints into :class:`STVONet`.

* DROID-SLAM release file: a plain state dict saved from ``DataParallel`` (keys prefixed
  ``module.``), whose ``update.weight.2.*`` / ``update.delta.2.*`` have more output channels than
  the 2 that DROID-VO uses; DROID slices them to ``[:2]`` before loading, and so do we. TPM / SAM
  parameters are then reported missing and keep their fresh (DROID-equivalent) initialisation.
* STVO checkpoint (written by :func:`save_checkpoint`): ``{"format": "stvo-net", "version": 1,
  "config": STVOConfig.to_dict(), "model": state_dict, ...extra}``.

Everything is read with ``torch.load(weights_only=True)``: no code from the file is executed.
A file that is not such a checkpoint raises :class:`stvo.errors.InputError` with a readable
message.

Example:
    >>> model, report = load_checkpoint("droid.pth", config=STVOConfig())
    >>> print(report.summary())
    DROID-SLAM checkpoint: 102 tensors loaded, 2 sliced to 2 outputs, 15 missing (fresh STVO parameters: update.tpm.*, sam.*), 0 unexpected
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch

from stvo.errors import InputError
from stvo.net.stvonet import STVOConfig, STVONet
from stvo.utils.atomic import atomic_path

CHECKPOINT_FORMAT = "stvo-net"
CHECKPOINT_VERSION = 1
BASE_PREFIXES = ("fnet.", "cnet.", "update.")  # DROID-VO parameters
STVO_PREFIXES = ("update.tpm.", "sam.")  # parameters added by STVO
DATAPARALLEL_PREFIX = "module."  # DROID's release file was saved from nn.DataParallel
SLICED_KEYS = ("update.weight.2.weight", "update.weight.2.bias", "update.delta.2.weight", "update.delta.2.bias")
HEAD_OUTPUTS = 2  # DROID-VO uses the first 2 output channels of the delta / weight heads
WRAPPER_KEYS = ("model", "state_dict", "model_state_dict", "net")  # common checkpoint wrappers


@dataclass
class LoadReport:
    """What a checkpoint load did."""

    kind: str  # "droid" or "stvo"
    loaded: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)  # model parameters not in the file (kept fresh)
    unexpected: list[str] = field(default_factory=list)  # file tensors the model has no use for (ignored)
    sliced: list[str] = field(default_factory=list)  # DROID head tensors sliced to 2 outputs
    extra: dict = field(default_factory=dict)  # the file's plain-value entries (read_checkpoint_extra)

    def summary(self) -> str:
        name = "DROID-SLAM" if self.kind == "droid" else "STVO"
        missing = f"{len(self.missing)} missing"
        if self.missing:
            groups = sorted({_group(k) for k in self.missing})
            missing += f" (fresh STVO parameters: {', '.join(groups)})" if all(k.startswith(STVO_PREFIXES) for k in self.missing) else f": {', '.join(self.missing[:6])}"
        unexpected = f"{len(self.unexpected)} unexpected" + (f": {', '.join(self.unexpected[:6])}" if self.unexpected else "")
        return f"{name} checkpoint: {len(self.loaded)} tensors loaded, {len(self.sliced)} sliced to {HEAD_OUTPUTS} outputs, {missing}, {unexpected}"


def _group(key: str) -> str:
    for p in STVO_PREFIXES:
        if key.startswith(p):
            return p + "*"
    return key


def _not_a_checkpoint(path: Path, why: str) -> InputError:
    return InputError(f"{path} is not a DROID-SLAM or STVO network checkpoint: {why}")


def read_checkpoint(path: str | os.PathLike) -> tuple[dict, str, dict | None]:
    """Read a checkpoint file.

    Args:
        path: ``droid.pth`` or an STVO checkpoint.
    Returns:
        ``(state_dict, kind, config_dict)``: tensors with ``module.`` stripped and DROID heads
        sliced, ``"droid"`` or ``"stvo"``, the stored config (``None`` for DROID files).
    Raises:
        InputError: missing file, not a torch file, or no network parameters inside.
    """
    return _read(path)[:3]


def _read(path: str | os.PathLike) -> tuple[dict, str, dict | None, dict]:
    """:func:`read_checkpoint` and, fourth, the plain-value entries beside the weights (``{}`` for
    DROID files), from one load of the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"network checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling / zip error means "not a checkpoint"
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise _not_a_checkpoint(path, f"torch.load failed ({reason[:200]})") from None
    if not isinstance(obj, Mapping):
        raise _not_a_checkpoint(path, f"it holds a {type(obj).__name__}, not a dictionary of tensors")
    kind, config, extra = "droid", None, {}
    if obj.get("format") == CHECKPOINT_FORMAT:
        extra = {k: v for k, v in obj.items() if k not in ("format", "version", "config", "model")}
        if int(obj.get("version", 0)) > CHECKPOINT_VERSION:
            raise InputError(f"{path}: STVO checkpoint version {obj.get('version')} is newer than this program ({CHECKPOINT_VERSION})")
        kind, config, obj = "stvo", obj.get("config"), obj.get("model")
        if not isinstance(obj, Mapping):
            raise _not_a_checkpoint(path, "its 'model' entry is not a state dict")
    else:
        for key in WRAPPER_KEYS:
            if isinstance(obj.get(key), Mapping):
                obj = obj[key]
                break
    state = {}
    for k, v in obj.items():
        if not isinstance(k, str):
            continue
        k = k[len(DATAPARALLEL_PREFIX):] if k.startswith(DATAPARALLEL_PREFIX) else k
        if torch.is_tensor(v):
            state[k] = v
    if not any(k.startswith(BASE_PREFIXES) for k in state):
        sample = ", ".join(list(map(str, obj.keys()))[:5]) or "nothing"
        raise _not_a_checkpoint(path, f"no fnet./cnet./update. parameters (found: {sample})")
    return state, kind, config, extra


def load_checkpoint(path: str | os.PathLike, model: STVONet | None = None, config: STVOConfig | None = None,
                    *, allow_missing_base: bool = False) -> tuple[STVONet, LoadReport]:
    """Load weights into a model (created from the file's / the given config when ``model`` is None).

    Args:
        path: ``droid.pth`` or an STVO checkpoint.
        model: model to load into (its config wins).
        config: config for a new model; default the file's (STVO) or ``STVOConfig()`` (DROID).
        allow_missing_base: accept files without some DROID base parameters (they stay random).
    Returns:
        ``(model, report)``.
    Raises:
        InputError: not a checkpoint, missing base parameters, or shapes that do not fit.
    """
    state, kind, stored, extra = _read(path)
    if model is None:
        if config is None:
            try:
                config = STVOConfig.from_dict(stored) if stored else STVOConfig()
            except (TypeError, ValueError) as exc:
                raise InputError(f"{path}: the stored network config is not understood by this program ({exc})") from None
        model = STVONet(config)
    report = LoadReport(kind, extra=extra)
    if kind == "droid":
        for k in SLICED_KEYS:
            if k in state and state[k].shape[0] > HEAD_OUTPUTS:
                state[k] = state[k][:HEAD_OUTPUTS]
                report.sliced.append(k)
    own = model.state_dict()
    bad = [f"{k}: file {tuple(v.shape)} vs model {tuple(own[k].shape)}" for k, v in state.items() if k in own and v.shape != own[k].shape]
    if bad:
        raise InputError(f"{path}: parameter shapes do not match this network ({len(bad)}): " + "; ".join(bad[:4]))
    report.loaded = [k for k in own if k in state]
    report.missing = [k for k in own if k not in state]
    report.unexpected = [k for k in state if k not in own]
    missing_base = [k for k in report.missing if not k.startswith(STVO_PREFIXES)]
    if missing_base and not allow_missing_base:
        raise InputError(f"{path}: incomplete network checkpoint, {len(missing_base)} DROID parameters missing: "
                         + ", ".join(missing_base[:6]))
    model.load_state_dict({k: state[k] for k in report.loaded}, strict=False)
    return model, report


def read_checkpoint_extra(path: str | os.PathLike) -> dict:
    """The plain-value entries that :func:`save_checkpoint` stored next to the weights (``{}`` for
    DROID files; the same checks and messages as for loading)."""
    return _read(path)[3]


def save_checkpoint(path: str | os.PathLike, model: STVONet, extra: dict | None = None) -> None:
    """Write an STVO checkpoint atomically (config + state dict + ``extra`` plain values)."""
    payload = dict(extra or {})
    payload.update(format=CHECKPOINT_FORMAT, version=CHECKPOINT_VERSION, config=model.config.to_dict(),
                   model={k: v.detach().cpu() for k, v in model.state_dict().items()})
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def read_training_state(path: str | os.PathLike) -> dict:
    """A resumable training state (``checkpoints/last.pt``, written by the trainer) as a dict.

    It holds the optimiser and the random generators' states (numpy's is not a tensor), so it is
    read with ``weights_only=False``: only the trainer's own file in its own output folder is read
    this way. Raises :class:`InputError` naming the file when it is damaged (truncated, not a torch
    file) or of another kind (not a dictionary).
    """
    path = Path(path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling / zip error means a damaged file
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{path}: damaged or not a training state (torch.load failed: {reason[:200]}); "
                         "delete it to resume from the weights, or pass --no-resume") from None
    if not isinstance(obj, Mapping):
        raise InputError(f"{path}: not a training state (it holds a {type(obj).__name__})")
    return dict(obj)
