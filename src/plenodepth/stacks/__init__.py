"""The Image Processing Toolkit: raw plenoptic image -> demosaiced image -> flower stacks.

``demosaic`` (plain OpenCV or white-image guided) and ``demosaic_capture`` (a capture's raw, as
every stage reads it), ``extract_crops`` / ``flower_stacks`` (one vectorised gather, bilinear or
snapped sub-pixel centres, resampled to the canonical 23.5 px micro-image pitch) around the
lenses of ``stack_lenses``, ``stack_targets`` (depth crops from the natural-frame ground truth),
``texture_score``, ``capture_stacks`` (one call for inference, a ``StackBatch``) and on-disk
training sets (``build_dataset``, ``StackDataset``, ``load_split_arrays``).

Everything else (lens masks and labels, the demosaicers' parts, crop geometry, augmentation)
lives in :mod:`plenodepth.stacks.demosaic`, :mod:`plenodepth.stacks.crops` and
:mod:`plenodepth.stacks.dataset`.
"""

from __future__ import annotations

from .crops import (
    CANONICAL_PITCH_PX,
    DEFAULT_SIZE,
    DEFAULT_TEXTURE_THRESHOLD,
    Sampling,
    StackBatch,
    capture_stacks,
    demosaic_capture,
    extract_crops,
    flower_stacks,
    stack_lenses,
    stack_targets,
    texture_score,
)
from .dataset import (
    BuildConfig,
    StackDataset,
    build_dataset,
    load_dataset_info,
    load_split_arrays,
)
from .demosaic import demosaic

__all__ = [
    "CANONICAL_PITCH_PX",
    "DEFAULT_SIZE",
    "DEFAULT_TEXTURE_THRESHOLD",
    "BuildConfig",
    "Sampling",
    "StackBatch",
    "StackDataset",
    "build_dataset",
    "capture_stacks",
    "demosaic",
    "demosaic_capture",
    "extract_crops",
    "flower_stacks",
    "load_dataset_info",
    "load_split_arrays",
    "stack_lenses",
    "stack_targets",
    "texture_score",
]
