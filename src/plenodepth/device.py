"""Choosing the torch device: one rule for training, inference and the priors."""

from __future__ import annotations

from .errors import PlenodepthError


def resolve_device(name: str = "auto") -> str:
    """``"auto"`` -> ``"cuda"`` when a GPU is present, else ``"mps"`` (Apple), else ``"cpu"``.

    An explicitly requested CUDA device that is not there is a user mistake, said in one line.
    """
    import torch

    if name == "auto":
        if torch.cuda.is_available():
            return "cuda"
        mps = getattr(torch.backends, "mps", None)
        return "mps" if mps is not None and mps.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise PlenodepthError(f"--device {name}: no CUDA device is available here; use cpu")
    return name
