"""Pickle-free model files: safetensors tensors plus a JSON model card / trainer state.

A shipped or exported model is ``NAME.safetensors`` with ``NAME.json`` beside it (the model
card). Training checkpoints add the optimiser's tensors and a JSON trainer state, so resuming
never unpickles anything either.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save

from ..errors import ModelError
from ..io import atomic_write_bytes, atomic_write_json
from .model import MicrolensDepthNet, ModelConfig

CARD_FORMAT = "plenodepth-model"
CARD_VERSION = 1


def save_model(
    model: MicrolensDepthNet, path: str | os.PathLike[str], card: dict[str, Any]
) -> None:
    """Write ``path`` (.safetensors) and its model card ``path.with_suffix('.json')``."""
    path = Path(path)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    full_card = {"format": CARD_FORMAT, "version": CARD_VERSION, **card}
    full_card["model"] = model.config.to_dict()
    atomic_write_bytes(path, save(tensors, metadata={"format": CARD_FORMAT}))
    atomic_write_json(path.with_suffix(".json"), full_card)


def read_card(path: str | os.PathLike[str]) -> dict[str, Any]:
    path = Path(path)
    card_path = path.with_suffix(".json")
    if not card_path.is_file():
        raise ModelError(f"{card_path}: model card missing (every .safetensors needs its .json)")
    try:
        card = json.loads(card_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ModelError(f"{card_path}: not valid JSON ({exc})") from None
    if card.get("format") != CARD_FORMAT:
        raise ModelError(f"{card_path}: not a plenodepth model card")
    return card


def load_model(
    path: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> tuple[MicrolensDepthNet, dict[str, Any]]:
    """Load a model and its card from safetensors (no pickle), in eval mode."""
    path = Path(path)
    if path.is_dir():
        path = path / "model.safetensors"
    if not path.is_file():
        raise ModelError(f"{path}: model weights not found")
    card = read_card(path)
    try:
        model = MicrolensDepthNet(ModelConfig.from_dict(card["model"]))
        state = load_file(str(path), device="cpu")
        model.load_state_dict(state, strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ModelError(f"{path}: weights do not match the model card ({exc})") from None
    return model.to(device).eval(), card


def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    state = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, s in state["state"].items():
        for k, v in s.items():
            if isinstance(v, torch.Tensor):
                tensors[f"opt.{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(pid), {})[k] = v
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def save_checkpoint(
    path: str | os.PathLike[str],
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    trainer_state: dict[str, Any],
) -> None:
    """Training checkpoint: ``path`` (.safetensors: model + optimiser) and ``path.json``."""
    path = Path(path)
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    opt_tensors, opt_meta = _flatten_optimizer(optimizer)
    tensors.update(opt_tensors)
    atomic_write_bytes(path, save(tensors))
    atomic_write_json(path.with_suffix(".json"), {"trainer": trainer_state, "optimizer": opt_meta})


def load_checkpoint(
    path: str | os.PathLike[str], model: torch.nn.Module, optimizer: torch.optim.Optimizer
) -> dict[str, Any]:
    """Restore model and optimiser from :func:`save_checkpoint`; returns the trainer state."""
    path = Path(path)
    try:
        tensors = load_file(str(path), device="cpu")
        meta = json.loads(path.with_suffix(".json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelError(f"{path}: unreadable checkpoint ({exc})") from None
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    state: dict[Any, dict[str, Any]] = {}
    for k, v in tensors.items():
        if k.startswith("opt."):
            _, pid, name = k.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    for pid, sc in meta["optimizer"]["scalars"].items():
        state.setdefault(int(pid), {}).update(sc)
    optimizer.load_state_dict({"state": state, "param_groups": meta["optimizer"]["param_groups"]})
    return meta["trainer"]
