"""Sparse metric depth from a capture with the Microlens Depth Network."""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Callable, Mapping
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ..capture import Capture
from ..errors import ModelError
from ..grid import MicrolensGrid
from ..optics import Camera
from ..sparse_depth import SparseDepth
from ..stacks.dataset import unit_float
from .card import ModelCard
from .checkpoint import load_model
from .consensus import neighbour_consensus
from .mirror import Mirror, combine_mirrored, mirror_for_tta, mirror_stacks
from .model import MicrolensDepthNet
from .target import require_optics, target_to_metres

if TYPE_CHECKING:
    from ..stacks import StackBatch

#: The shipped camera-independent network (``plenodepth/weights``): the default for every camera
#: inside its envelope.
DEFAULT_MODEL = "mdn-any"
#: Shipped networks made for one camera, preferred on that camera (and only there): each was
#: measured more accurate on its own camera than the camera-independent one (docs/results).
CAMERA_MODELS: tuple[str, ...] = ("mdn-r5-like",)

#: Optics that must agree between the training camera and the capture (relative tolerance).
_OPTICS_KEYS = ("focal_length_mm", "mla_distance_mm", "sensor_distance_mm", "pitch_mm")
_OPTICS_RTOL = 0.01


def default_model_path(camera: Camera | None = None, grid: MicrolensGrid | None = None) -> Path:
    """The shipped default weights for a capture of ``camera`` (and ``grid``): a camera's own
    network (:data:`CAMERA_MODELS`) where one fits it, else the camera-independent
    :data:`DEFAULT_MODEL`; without a camera, :data:`DEFAULT_MODEL`."""
    if camera is not None:
        for name in CAMERA_MODELS:
            path = shipped_model_path(name)
            if not path.is_file():
                continue
            card = _shipped_card(path)
            try:
                check_compatible(card, camera, card.rings if card.rings is not None else 1,
                                 name, grid)  # fmt: skip
            except ModelError:
                continue
            return path
    return shipped_model_path(DEFAULT_MODEL)


@functools.lru_cache(maxsize=8)
def _shipped_card(path: Path) -> ModelCard:
    """A shipped network's card, read once per process (the package's files do not change
    under a running pipeline, which asks for every shot)."""
    return ModelCard.read(path)


def shipped_model_path(name: str) -> Path:
    """``plenodepth/weights/NAME.safetensors`` (whether or not it exists)."""
    return Path(str(resources.files("plenodepth") / "weights" / f"{name}.safetensors"))


def shipped_model_names() -> tuple[str, ...]:
    """Names of the networks that ship with plenodepth (``--model NAME`` takes them)."""
    folder = Path(str(resources.files("plenodepth") / "weights"))
    return tuple(sorted(p.stem for p in folder.glob("*.safetensors")))


#: A model as the inference functions take it: a path, an already loaded ``(net, card)`` pair
#: (the card a :class:`ModelCard` or its JSON mapping) or None for the shipped default.
ModelSpec = (
    str | os.PathLike[str] | tuple[MicrolensDepthNet, ModelCard | Mapping[str, Any]] | None
)


def resolve_model(
    model: ModelSpec,
    device: str | torch.device = "cpu",
    camera: Camera | None = None,
    grid: MicrolensGrid | None = None,
) -> tuple[MicrolensDepthNet, ModelCard]:
    """A loaded ``(model, card)`` from a path, a shipped name, an already loaded pair, or (None)
    the shipped default for ``camera`` (:func:`default_model_path`)."""
    if isinstance(model, tuple):
        net, card = model
        return net, ModelCard.coerce(card)
    path = default_model_path(camera, grid) if model is None else Path(model)
    if model is not None and not path.exists() and str(model) in shipped_model_names():
        path = shipped_model_path(str(model))  # a shipped network by name
    if model is None and not path.is_file():
        raise ModelError(
            f"{path}: the shipped default weights are missing from this installation; "
            "reinstall plenodepth or pass --model RUN_DIR/model.safetensors"
        )
    return load_model(path, device=device)


def check_compatible(
    card: ModelCard | Mapping[str, Any],
    camera: Camera | None,
    rings: int,
    where: str,
    grid: MicrolensGrid | None = None,
) -> None:
    """Refuse a model trained for other optics or another flower-stack layout (and, for a
    sweep front end, another lattice: its warps are built for the training lattice)."""
    card = ModelCard.coerce(card)
    if card.rings != rings:
        raise ModelError(f"{where}: model reads rings={card.rings}, not rings={rings}")
    if grid is not None and card.model is not None and card.model.front_end == "sweep":
        from .sweep_features import member_offsets_match

        if not member_offsets_match(grid, rings, card.model.sweep_offsets_px):
            raise ModelError(
                f"{where}: the model's plane-sweep front end was built for another microlens "
                "lattice (pitch or rotation differ by more than 0.2 px over a stack); train a "
                "model on captures of this camera"
            )
    if card.target == "apparent":
        _check_envelope(card, camera, grid, where)
        return
    trained = card.camera
    if camera is None or not isinstance(trained, dict):
        return
    for key in _OPTICS_KEYS:
        a, b = float(trained[key]), float(getattr(camera, key))
        if abs(a - b) > _OPTICS_RTOL * abs(b):
            raise ModelError(
                f"{where}: model was trained for camera {trained.get('name')!r} ({key} = {a:g}) "
                f"but the capture's camera {camera.name!r} has {key} = {b:g}; use a "
                "camera-independent model (the shipped default), adapt one to this camera "
                "(`plenodepth adapt`) or pass the matching --model"
            )


def _check_envelope(
    card: ModelCard, camera: Camera | None, grid: MicrolensGrid | None, where: str
) -> None:
    """A camera-independent network runs on any camera inside its card's envelope."""
    camera = require_optics(camera, where, card.name)
    envelope = card.camera_envelope
    if envelope is None:
        return
    bad = envelope.violations(camera, grid)
    if bad:
        raise ModelError(
            f"{where}: camera {camera.name!r} lies outside the envelope model "
            f"{card.name or '(unnamed)'} was trained on: {'; '.join(bad)}; fine-tune it to this "
            "camera with `plenodepth adapt --camera calibration.json --out MODEL_DIR`"
        )


#: Stacks per inference batch on the CPU: 512 keeps a batch's activations in cache (a full
#: 2048^2 r5-like shot, 2 cores: 0.92-0.98 s at 512, 1.26-1.45 s at 2048, the same outputs
#: bit for bit); accelerators take bigger batches.
CPU_BATCH_SIZE = 512
ACCELERATOR_BATCH_SIZE = 4096


def inference_batch_size(device: str | torch.device = "cpu") -> int:
    """Default stacks per batch for inference on ``device``."""
    return CPU_BATCH_SIZE if torch.device(device).type == "cpu" else ACCELERATOR_BATCH_SIZE


def predict_stacks(
    model: MicrolensDepthNet,
    stacks: np.ndarray,
    batch_size: int | None = None,
    device: str = "cpu",
) -> np.ndarray:
    """Centre-lens depth [m] of ``(N, C, S, S)`` uint8 or float [0, 1] stacks, batched."""
    return predict_stacks_with_uncertainty(model, stacks, batch_size, device)[0]


def predict_stacks_with_uncertainty(
    model: MicrolensDepthNet,
    stacks: np.ndarray | StackBatch | Any,
    batch_size: int | None = None,
    device: str = "cpu",
    rows: np.ndarray | None = None,
    gather_on_device: bool | None = None,
    mirror: Mirror | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Centre-lens depth [m] and relative uncertainty (None for a model without that channel,
    see :meth:`MicrolensDepthNet.relative_uncertainty`) of ``(N, C, S, S)`` stacks, in batches
    of ``batch_size`` (default :func:`inference_batch_size`).

    ``stacks`` may be a :class:`~plenodepth.stacks.StackBatch`, whose stacks are then assembled
    one batch at a time: on the CPU into one reused numpy buffer, on an accelerator (or with
    ``gather_on_device``) by torch indexing of the lens crops uploaded once (a seventh of the
    bytes of the assembled stacks). ``rows`` (indices) restricts the prediction to those stacks,
    and the results are ``(len(rows),)``. ``mirror`` (the lattice's
    :meth:`~plenodepth.grid.MicrolensGrid.stack_mirror`) also runs each stack's exact mirror and
    combines the two looks (:func:`plenodepth.sparse.mirror.combine_mirrored`).
    """
    from ..stacks.crops import StackBatch

    batch_size = batch_size or inference_batch_size(device)
    n = len(stacks) if rows is None else len(rows)
    dev = torch.device(device)
    fetch: Callable[[int, int], torch.Tensor]
    if not isinstance(stacks, StackBatch):  # an array, a memory map or a lazy row view
        array = stacks

        def fetch(s: int, e: int) -> torch.Tensor:
            x = array[s:e] if rows is None else array[rows[s:e]]
            return torch.from_numpy(unit_float(x)).to(dev)
    elif gather_on_device or (gather_on_device is None and dev.type != "cpu"):
        index = torch.as_tensor(
            stacks.members if rows is None else stacks.members[np.asarray(rows, np.intp)],
            dtype=torch.int64, device=dev,
        )  # fmt: skip
        crops = torch.as_tensor(stacks.crops, device=dev)
        crops = crops.float().div_(255.0) if crops.dtype == torch.uint8 else crops.float()

        def fetch(s: int, e: int) -> torch.Tensor:
            return crops[index[s:e]].flatten(1, 2)  # (n, K, 3, S, S) -> (n, 3 K, S, S)
    else:
        batch = stacks
        index_np = np.arange(len(batch)) if rows is None else np.asarray(rows, dtype=np.intp)
        item = (batch.channels, batch.size, batch.size)
        buffer = np.empty((min(batch_size, max(n, 1)), *item), dtype=batch.crops.dtype)

        def fetch(s: int, e: int) -> torch.Tensor:
            return torch.from_numpy(unit_float(batch.gather(index_np[s:e], out=buffer))).to(dev)

    return _predict(model, n, fetch, batch_size, mirror)


@torch.inference_mode()
def _predict(
    model: MicrolensDepthNet,
    n: int,
    fetch: Callable[[int, int], torch.Tensor],
    batch_size: int,
    mirror: Mirror | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The network over stacks ``fetch(start, end)`` (tensors on the model's device), and over
    their mirrors when ``mirror`` is given."""
    model.eval()
    z = np.empty(n, dtype=np.float32)
    unc = np.empty(n, dtype=np.float32) if model.config.uncertainty else None
    for s in range(0, n, batch_size):
        e = min(n, s + batch_size)
        x = fetch(s, e)
        depth, u = model.centre_prediction(x)
        if mirror is not None:
            look = model.centre_prediction(mirror_stacks(x, mirror))
            depth, u = combine_mirrored(depth, u, *look)
        # Copied out before the next fetch overwrites a reused input buffer.
        z[s:e] = depth.float().cpu().numpy()
        if unc is not None and u is not None:
            unc[s:e] = u.float().cpu().numpy()
    return z, unc


#: Default relative-uncertainty limit of the sparse filter for networks that predict it:
#: keep the lenses whose expected absolute depth error is at most 10 %.
DEFAULT_MAX_UNCERTAINTY = 0.10
#: The uncertainty filter never leaves fewer lenses than this (of those passing the texture
#: filter): the dense stage needs points to align to, and on a tiny or very noisy capture the
#: most certain few are still the best evidence there is.
MIN_KEPT_LENSES = 16


def _scatter(values: np.ndarray, rows: np.ndarray, n: int) -> np.ndarray:
    out = np.full(n, np.nan, dtype=np.float32)
    out[rows] = values
    return out


def sparse_from_batch(
    net: MicrolensDepthNet,
    card: ModelCard | Mapping[str, Any],
    batch: StackBatch,
    texture_threshold: float | None = None,
    device: str = "cpu",
    batch_size: int | None = None,
    max_uncertainty: float | None = None,
    camera: Camera | None = None,
    textured_only: bool = True,
    mirror: Mirror | None = None,
) -> SparseDepth:
    """Run the network on a capture's stacks; ``camera`` turns a camera-independent network's
    apparent virtual depth into metres (:mod:`plenodepth.sparse.target`).

    ``kept`` is the texture filter's verdict and, for a network with an uncertainty channel,
    also ``uncertainty <= max_uncertainty`` (default: the model card's, else
    :data:`DEFAULT_MAX_UNCERTAINTY`; ``inf`` turns it off). Should that leave fewer than
    :data:`MIN_KEPT_LENSES`, the most certain textured lenses are kept instead, with a warning.
    ``textured_only`` (default) runs the network only on the lenses that pass the texture filter,
    about a third fewer stacks on a full r5-like shot: without parallax to read, the depth of the
    others is a guess that no filter keeps, and the dense solver is as accurate without it
    (docs/results, dense: held-out random scenes 20.66 -> 19.08 % MARE, RGB-D 9.18 -> 9.19 %).
    Their depth and uncertainty are NaN; ``False`` runs every lens (evaluations of all lenses).
    ``mirror``: mirror test-time augmentation with the lattice's stack mirror (twice the
    network time; see :mod:`plenodepth.sparse.mirror`).
    """
    from ..stacks import DEFAULT_TEXTURE_THRESHOLD

    card = ModelCard.coerce(card)
    thr = texture_threshold
    if thr is None:
        thr = card.texture_threshold
    if thr is None:
        thr = DEFAULT_TEXTURE_THRESHOLD
    texture = np.asarray(batch.texture, dtype=np.float32)
    textured = texture >= thr
    rows = np.flatnonzero(textured) if textured_only else None
    raw, unc = predict_stacks_with_uncertainty(net, batch, batch_size, device, rows,
                                               mirror=mirror)  # fmt: skip
    if rows is not None:  # back to one value per stack, NaN where the network did not run
        raw = _scatter(raw, rows, len(batch))
        unc = None if unc is None else _scatter(unc, rows, len(batch))
    # The filter reads the network's own uncertainty (relative, in its target quantity: what the
    # card's max_uncertainty was calibrated on); SparseDepth carries the metric one.
    z, unc_m = target_to_metres(raw, unc, camera, net.config.target)
    kept = textured & np.isfinite(z) & (z > 0)
    info: dict[str, Any] = {"texture_threshold": thr, "model": card.name}
    score = texture
    if unc is not None:
        limit = max_uncertainty
        if limit is None:
            limit = card.max_uncertainty
        if limit is None:
            limit = DEFAULT_MAX_UNCERTAINTY
        certain = kept & (unc <= limit)
        n_certain = int(certain.sum())
        if n_certain < min(MIN_KEPT_LENSES, kept.sum()):
            n_keep = min(MIN_KEPT_LENSES, int(kept.sum()))
            order = np.flatnonzero(kept)[np.argsort(unc[kept], kind="stable")[:n_keep]]
            certain = np.zeros_like(kept)
            certain[order] = True
            warnings.warn(
                f"only {n_certain} lenses are within the uncertainty "
                f"limit {limit:g}; kept the {n_keep} most certain instead (their predicted "
                f"error reaches {float(unc[order].max()):.2f}); pass --max-uncertainty to "
                "choose the limit yourself",
                stacklevel=2,
            )
        kept = certain
        info["max_uncertainty"] = limit
        score = (1.0 / (1.0 + unc)).astype(np.float32)
    if net.config.target != "metric":
        info["target"] = net.config.target
    if mirror is not None:
        info["mirror_tta"] = True
    return SparseDepth(
        xy=np.asarray(batch.centres, dtype=np.float64), z_m=z, texture=texture, kept=kept,
        lens_index=np.asarray(batch.lens_index), score=score, method="network", info=info,
        uncertainty=unc_m,
    )  # fmt: skip


def predict(
    capture: Capture,
    model: ModelSpec = None,
    texture_threshold: float | None = None,
    device: str = "cpu",
    batch_size: int | None = None,
    max_uncertainty: float | None = None,
    textured_only: bool = True,
    mirror_tta: bool = False,
    consensus: bool = True,
) -> SparseDepth:
    """Sparse metric depth of every complete flower stack in ``capture``.

    ``kept`` marks the points that pass the texture filter (``texture >= texture_threshold``;
    the default comes from the model card, else ``plenodepth.stacks.DEFAULT_TEXTURE_THRESHOLD``)
    and, when the network predicts its uncertainty, ``uncertainty <= max_uncertainty``.
    ``textured_only`` as for :func:`sparse_from_batch`; ``mirror_tta`` also predicts each
    stack's exact lattice mirror and combines the two (:mod:`plenodepth.sparse.mirror`);
    ``consensus`` pools each lens's depth with its agreeing neighbours
    (:mod:`plenodepth.sparse.consensus`), as the pipeline's network stage does.
    """
    from ..stacks import capture_stacks

    net, card = resolve_model(model, device=device, camera=capture.camera, grid=capture.grid)
    where = str(capture.path) if capture.path is not None else "capture"
    check_compatible(card, capture.camera, net.config.rings, where, capture.grid)
    batch = capture_stacks(capture, rings=net.config.rings, size=net.config.size)
    mirror = mirror_for_tta(capture.grid, net.config.rings) if mirror_tta else None
    sparse = sparse_from_batch(
        net, card, batch, texture_threshold, device, batch_size, max_uncertainty, capture.camera,
        textured_only, mirror,
    )
    return neighbour_consensus(sparse, capture.grid, camera=capture.camera) if consensus else sparse
