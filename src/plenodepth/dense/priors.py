"""Dense inverse-depth priors from the natural (total-focus) image.

The dense stage fixes a prior's unknown scale and shift with the sparse metric points
(``1/z = s * prior + t``, see :mod:`plenodepth.dense.align`). Every prior returns inverse depth,
larger = nearer, so the aligner never has to know which one it got:

* :class:`DepthAnythingPrior` - a Hugging Face depth-estimation checkpoint (Depth Anything V1/V2
  by default). Relative checkpoints give relative inverse depth (disparity); metric checkpoints
  give metres, returned as ``1/depth`` with ``is_metric_inverse = True``.
* :class:`GuidedPrior` - no weights at all: image-guided completion of the sparse metric points
  (edge-aware thin-plate smoothing on a coarse grid, then joint-bilateral upsampling). Its output
  is already metric inverse depth, so the alignment should come out near identity.
* :class:`~plenodepth.dense.onnx_prior.OnnxDepthPrior` - any exported monocular depth model
  (``.onnx``) run by onnxruntime; its output kind (relative or metric, depth or inverse depth) is
  declared by the user or the model's metadata (see :mod:`plenodepth.dense.onnx_prior`).
* :func:`make_prior` - ``"depth-anything"``, ``"guided"``, ``"onnx"`` or ``"auto"`` (Depth
  Anything from the local cache if it is there, else the guided prior with a warning saying why).

Pixel coordinates are ``(x, y)``: x to the right, y down, origin at the centre of the top-left
pixel (as in :mod:`plenodepth.grid`).
"""

from __future__ import annotations

import contextlib
import inspect
import os
import time
import warnings
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from plenodepth.device import resolve_device
from plenodepth.errors import ModelError

FloatImage = NDArray[np.float32]

#: The default checkpoint: Depth Anything V2 Small (Apache-2.0; Base/Large are non-commercial).
DEFAULT_MODEL = "depth-anything/Depth-Anything-V2-Small-hf"
#: Names :func:`make_prior` accepts.
PRIOR_NAMES = ("depth-anything", "guided", "onnx", "auto")
#: Model types whose output is metric depth even without ``depth_estimation_type == "metric"``.
METRIC_MODEL_TYPES = frozenset({"zoedepth", "depth_pro", "glpn"})
#: Seconds to wait for the Hub before declaring it unreachable (instead of minutes of retries).
HUB_PROBE_TIMEOUT_S = 3.0
#: Guided prior: coarse-grid nodes per sample spacing when ``cell_px`` is not given.
NODES_PER_SPACING = 2.5

# DINOv2 statistics, for a checkpoint folder that lacks preprocessor_config.json.
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


@runtime_checkable
class RelativeDepthPrior(Protocol):
    """A dense prior: inverse depth (larger = nearer) for every pixel of the natural image.

    ``is_metric_inverse`` is True when the output is already metric inverse depth (1/m), so the
    affine alignment to the sparse points should be close to ``s = 1, t = 0``.
    """

    name: str
    is_metric_inverse: bool

    def predict(
        self,
        image_rgb: NDArray[Any],
        sparse_xy: NDArray[np.floating[Any]] | None = None,
        sparse_z: NDArray[np.floating[Any]] | None = None,
    ) -> FloatImage:
        """(H, W) float32 inverse depth for an (H, W, 3) RGB image."""


def network_input_size(height: int, width: int, scale: float, multiple: int) -> tuple[int, int]:
    """``(height, width)`` scaled by ``scale`` and rounded to multiples of ``multiple`` (at least
    one multiple): the input size of a ViT with patch size ``multiple`` (14 for DINOv2), aspect
    ratio kept as well as the rounding allows."""
    m = multiple
    return (max(m, round(height * scale / m) * m), max(m, round(width * scale / m) * m))


def _rgb_float01(image: ArrayLike) -> FloatImage:
    """(H, W, 3) float32 in [0, 1] from uint8 / uint16 / float RGB (grey is replicated)."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"image_rgb must have shape (H, W, 3), got {np.asarray(image).shape}")
    if img.dtype == np.uint8:
        return img.astype(np.float32) / np.float32(255.0)
    if img.dtype == np.uint16:
        return img.astype(np.float32) / np.float32(65535.0)
    if np.issubdtype(img.dtype, np.floating):
        out = img.astype(np.float32)
        if not np.all(np.isfinite(out)):
            raise ValueError("image_rgb contains NaN or inf values")
        return np.clip(out, 0.0, 1.0)
    raise ValueError(f"image_rgb must be uint8, uint16 or float in [0, 1], got {img.dtype}")


# --------------------------------------------------------------------------------------------
# Depth Anything (any Hugging Face depth-estimation checkpoint)
# --------------------------------------------------------------------------------------------


def _env_offline() -> bool:
    # Read at call time: huggingface_hub reads these once at import.
    for var in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"):
        if os.environ.get(var, "").strip().lower() in {"1", "true", "yes", "on"}:
            return True
    return False


def _looks_like_path(model: str) -> bool:
    """A folder path rather than a Hub id ("owner/name" has exactly one slash, no prefix)."""
    return (
        model.startswith((".", "/", "~", "\\"))
        or model.count("/") > 1
        or "\\" in model
        or (len(model) > 1 and model[1] == ":")
    )


def _download_hint(model_id: str) -> str:
    return (
        f"on a machine with network run `hf download {model_id} --local-dir DIR` "
        "(older huggingface_hub: `huggingface-cli download`), copy DIR here and pass "
        "--prior-model DIR, or use --prior guided, which needs no weights"
    )


def _hub_reachable(timeout_s: float) -> str | None:
    """None if the Hub answers at all, else why not (one short phrase)."""
    try:
        from huggingface_hub import constants
        from huggingface_hub.utils import get_session

        # Any HTTP answer, even an error status, proves the network path works; the session
        # honours the user's proxy settings and HF_ENDPOINT like the real download would.
        get_session().head(constants.ENDPOINT, timeout=timeout_s)
    except Exception as err:  # noqa: BLE001 - any failure means "cannot download now"
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        return f"cannot reach the Hugging Face Hub ({first[:120]})"
    return None


@contextlib.contextmanager
def _quiet_transformers() -> Iterator[None]:
    """Silence transformers' warnings while resolving the processor.

    Without torchvision, transformers 5 warns that it falls back to the PIL processor; only the
    processor's normalisation constants are used here, so the advice would mislead.
    """
    from transformers.utils import logging as hf_logging

    level = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()
    try:
        yield
    finally:
        hf_logging.set_verbosity(level)


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return (text[:200] + "...") if len(text) > 200 else text


class DepthAnythingPrior:
    """Relative (or metric) inverse depth from a Hugging Face depth-estimation checkpoint.

    Loads ``AutoModelForDepthEstimation`` (Depth Anything V1/V2 and, as far as their inputs
    allow, other depth checkpoints such as DPT) from a Hub id or a local folder, with the
    normalisation constants of its ``AutoImageProcessor``.

    Resizing follows Depth Anything (and ``DPTImageProcessor`` whenever it shrinks the image,
    the usual case): the **shorter** side becomes ``input_size`` rounded to a multiple of the
    patch size (14), the longer side keeps the aspect ratio, rounded to a multiple of 14 as well.
    The paper used 1024; the checkpoints were trained at 518. The prediction is upsampled
    bilinearly to the input size.

    Args:
        model: Hub id or local folder holding config.json, weights and preprocessor_config.json.
        input_size: network resolution of the shorter side, in pixels.
        device: "auto" (CUDA, else Apple MPS, else CPU), or any torch device string.
        local_files_only: True - never download (Hub cache or folder only). False - use the
            cache if it has the files, else download. None - True when HF_HUB_OFFLINE (or
            TRANSFORMERS_OFFLINE) is set, else False.
        metric: override the detection of metric checkpoints (None: detect from the config and
            the id, see :attr:`is_metric_inverse`).

    Raises:
        ModelError: transformers missing, or weights neither cached nor downloadable; the one
            line says what to run on a machine with network.
    """

    name = "depth-anything"

    def __init__(
        self,
        model: str | os.PathLike[str] = DEFAULT_MODEL,
        input_size: int = 518,
        device: str = "auto",
        local_files_only: bool | None = None,
        metric: bool | None = None,
    ) -> None:
        if int(input_size) < 1:
            raise ValueError(f"input_size must be a positive number of pixels, got {input_size}")
        self.model_id = os.fspath(model)
        self.device = resolve_device(device)
        self._model, processor = self._load(self.model_id, local_files_only)
        config = self._model.config
        self.multiple = self._patch_multiple(config, processor)
        self.input_size = max(self.multiple, round(int(input_size) / self.multiple) * self.multiple)
        mean = getattr(processor, "image_mean", None) or _IMAGENET_MEAN
        std = getattr(processor, "image_std", None) or _IMAGENET_STD
        self._normalise = processor is None or bool(getattr(processor, "do_normalize", True))
        self._mean = np.asarray(mean, dtype=np.float32).reshape(3, 1, 1)
        self._std = np.asarray(std, dtype=np.float32).reshape(3, 1, 1)
        if metric is None:
            metric = (
                getattr(config, "depth_estimation_type", None) == "metric"
                # Only the repo / folder name: a parent folder called "metric" says nothing.
                or "metric" in Path(self.model_id.rstrip("/\\")).name.lower()
                or getattr(config, "model_type", "") in METRIC_MODEL_TYPES
            )
        #: True for metric checkpoints: :meth:`predict` returns 1/depth in 1/m.
        self.is_metric_inverse = bool(metric)
        #: (height, width) the network saw in the last :meth:`predict`.
        self.last_network_size: tuple[int, int] | None = None

    @staticmethod
    def _patch_multiple(config: Any, processor: Any) -> int:
        multiple = getattr(processor, "ensure_multiple_of", None)
        if not multiple:
            backbone = getattr(config, "backbone_config", None)
            multiple = getattr(config, "patch_size", None) or getattr(backbone, "patch_size", 14)
        if isinstance(multiple, (list, tuple)):
            multiple = max(multiple)
        return max(1, int(multiple))

    def _load(self, model_id: str, local_files_only: bool | None) -> tuple[Any, Any]:
        try:
            import torch
            from transformers import AutoImageProcessor, AutoModelForDepthEstimation
        except ImportError as err:
            raise ModelError(
                f"the Depth Anything prior needs transformers ({_one_line(err)}); install it with "
                "`pip install 'plenodepth[foundation]'` or use --prior guided"
            ) from err

        path = Path(model_id).expanduser()
        offline = _env_offline() if local_files_only is None else bool(local_files_only)
        if path.is_dir():
            source, cache_only = str(path), True
        elif path.exists() or _looks_like_path(model_id):
            what = "is not a folder" if path.exists() else "does not exist"
            raise ModelError(
                f"prior model folder {model_id!r} {what}; {_download_hint(DEFAULT_MODEL)}"
            )
        else:
            source, cache_only = model_id, True

        def from_pretrained(files_only: bool) -> Any:
            return AutoModelForDepthEstimation.from_pretrained(
                source, local_files_only=files_only, dtype=torch.float32
            )

        # The cache (or folder) first, without touching the network: fast, and works offline.
        try:
            model = from_pretrained(True)
        except Exception as err:  # noqa: BLE001 - transformers raises OSError, ValueError, ...
            if path.is_dir():
                raise ModelError(
                    f"cannot load prior model folder {model_id!r} ({_one_line(err)}); it needs "
                    f"config.json and model.safetensors: {_download_hint(DEFAULT_MODEL)}"
                ) from err
            if offline:
                why = "HF_HUB_OFFLINE is set" if _env_offline() else "local_files_only=True"
                raise ModelError(
                    f"Depth Anything weights {model_id!r} are not in the local Hugging Face "
                    f"cache and downloads are off ({why}); {_download_hint(model_id)}"
                ) from err
            unreachable = _hub_reachable(HUB_PROBE_TIMEOUT_S)
            if unreachable:
                raise ModelError(
                    f"Depth Anything weights {model_id!r} are not in the local Hugging Face "
                    f"cache and {unreachable}; {_download_hint(model_id)}"
                ) from err
            cache_only = False
            try:
                model = from_pretrained(False)
            except Exception as err2:  # noqa: BLE001
                raise ModelError(
                    f"cannot download Depth Anything weights {model_id!r} "
                    f"({_one_line(err2)}); check the model id, or {_download_hint(model_id)}"
                ) from err2
        model.eval().to(self.device)
        try:
            with _quiet_transformers():
                processor = AutoImageProcessor.from_pretrained(source, local_files_only=cache_only)
        except Exception:  # noqa: BLE001 - only mean/std are needed; fall back to DINOv2's
            processor = None
        return model, processor

    def network_size(self, height: int, width: int) -> tuple[int, int]:
        """(height, width) the network sees for an image of this size."""
        return network_input_size(height, width, self.input_size / min(height, width),
                                  self.multiple)  # fmt: skip

    def predict(
        self,
        image_rgb: NDArray[Any],
        sparse_xy: NDArray[np.floating[Any]] | None = None,
        sparse_z: NDArray[np.floating[Any]] | None = None,
    ) -> FloatImage:
        """(H, W) float32 inverse depth; the sparse points are not used by this prior."""
        import torch
        import torch.nn.functional as F

        rgb = _rgb_float01(image_rgb)
        h, w = rgb.shape[:2]
        nh, nw = self.network_size(h, w)
        self.last_network_size = (nh, nw)
        x = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1)))[None].to(self.device)
        with torch.inference_mode():
            # Antialiased bicubic matches the processor's PIL resize (resample=3) when shrinking.
            x = F.interpolate(x, size=(nh, nw), mode="bicubic", align_corners=False, antialias=True)
            x = x.clamp_(0.0, 1.0)
            if self._normalise:
                mean = torch.from_numpy(self._mean).to(x.device)
                std = torch.from_numpy(self._std).to(x.device)
                x = (x - mean) / std
            pred = self._model(pixel_values=x).predicted_depth
            if pred.ndim == 3:
                pred = pred[:, None]
            pred = F.interpolate(pred.float(), size=(h, w), mode="bilinear", align_corners=False)
            out = pred[0, 0].cpu().numpy().astype(np.float32)
        if self.is_metric_inverse:
            # Metres -> 1/m; the floor keeps a zero-depth pixel finite instead of inf.
            out = np.float32(1.0) / np.maximum(out, np.float32(1e-6))
        return out


# --------------------------------------------------------------------------------------------
# Guided prior: image-guided completion of the sparse metric points
# --------------------------------------------------------------------------------------------


def _diff_operator(columns: list[NDArray[np.int64]], coefs: tuple[float, ...], n: int) -> Any:
    """Sparse matrix whose row r is ``sum_k coefs[k] * u[columns[k][r]]``."""
    import scipy.sparse as sp

    m = columns[0].size
    rows = np.tile(np.arange(m), len(columns))
    vals = np.concatenate([np.full(m, c) for c in coefs])
    return sp.csr_matrix((vals, (rows, np.concatenate(columns))), shape=(m, n))


class GuidedPrior:
    """Metric inverse depth by image-guided completion of the sparse points; no weights needed.

    Inverse depth ``u = 1/z`` is solved on a coarse grid of nodes every ``cell_px`` pixels
    (default: the sample spacing ``sqrt(H W / N)`` / 2.5) by minimising

        sum_i w_i ((B u)_i - 1/z_i)^2
        + smoothness * sum a (u_xx^2 + 2 u_xy^2 + u_yy^2)         (thin plate, discrete)
        + 1e-3 * smoothness * sum (a + 0.01) (u_x^2 + u_y^2)

    Inverse depth is linear in the pixel coordinates on any plane (perspective), so the
    second-order (thin-plate) term costs nothing on slanted planes and reproduces them exactly;
    the weak first-order term only keeps regions without samples well posed. The affinities
    ``a = exp(-|g_p - g_q|^2 / (2 sigma_color^2))`` come from the CIELAB colour of the natural
    image at the nodes, so smoothing stops at colour edges. ``B`` interpolates the grid at each
    sample bilinearly, with the four weights scaled by the sample's colour similarity to each node
    so that a sample next to an edge constrains only its own side. ``w`` starts at 1 and is
    re-weighted ``robust_iters`` times (Cauchy) so that outlier samples lose their pull; the
    same iterations relax smoothness terms across jumps in ``u`` that the colours do not show.
    Each iteration is one sparse Cholesky-like factorisation (SuperLU, symmetric mode).

    The grid is upsampled by a joint-bilateral filter over the 4x4 nearest nodes in which every
    node contributes its first-order Taylor extrapolation (edge-aware gradient) instead of its
    value: slanted planes stay exact, and each pixel takes its depth from the nodes of its colour.
    The output is clipped to ``[d_min / 2, 2 d_max]`` of the sample inverse depths so that
    extrapolation into regions without samples stays finite and in front of the camera.
    """

    name = "guided"
    is_metric_inverse = True
    #: Built from the sparse points themselves: the dense solver does not read it.
    is_point_derived = True

    def __init__(
        self,
        cell_px: int | None = None,
        smoothness: float = 4.0,
        sigma_color: float = 6.0,
        robust_iters: int = 2,
        guide_blur_px: float = 1.0,
        max_nodes: int = 150_000,
        break_threshold: float = 0.005,
    ) -> None:
        if cell_px is not None and int(cell_px) < 1:
            raise ValueError(f"cell_px must be >= 1, got {cell_px}")
        if not smoothness > 0:
            raise ValueError(f"smoothness must be > 0, got {smoothness}")
        if not sigma_color > 0:
            raise ValueError(f"sigma_color must be > 0 (CIELAB units), got {sigma_color}")
        if not break_threshold > 0:
            raise ValueError(f"break_threshold must be > 0, got {break_threshold}")
        if int(max_nodes) < 4:
            raise ValueError(f"max_nodes must be >= 4, got {max_nodes}")
        self.cell_px = None if cell_px is None else int(cell_px)
        self.smoothness = float(smoothness)
        self.sigma_color = float(sigma_color)
        self.robust_iters = max(0, int(robust_iters))
        self.guide_blur_px = float(guide_blur_px)
        self.max_nodes = int(max_nodes)
        self.break_threshold = float(break_threshold)
        #: Diagnostics of the last :meth:`predict`: cell size, node and point counts, timings.
        self.last_info: dict[str, float] = {}

    # ---- inputs --------------------------------------------------------------------------

    @staticmethod
    def _points(
        xy: ArrayLike | None, z: ArrayLike | None, h: int, w: int
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if xy is None or z is None:
            raise ValueError(
                "the guided prior densifies the sparse metric points: pass sparse_xy (N, 2) "
                "and sparse_z (N,)"
            )
        pts = np.asarray(xy, dtype=np.float64)
        zz = np.asarray(z, dtype=np.float64).ravel()
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] != zz.size:
            raise ValueError(
                f"sparse_xy must have shape (N, 2) and sparse_z (N,), got {pts.shape} and "
                f"{np.asarray(z).shape}"
            )
        # Points the pipeline could not measure (NaN, z <= 0) or that lie off the image are
        # simply not evidence; dropping them is the documented behaviour, not an error.
        keep = (
            np.all(np.isfinite(pts), axis=1)
            & np.isfinite(zz)
            & (zz > 0)
            & (pts[:, 0] >= -0.5)
            & (pts[:, 0] <= w - 0.5)
            & (pts[:, 1] >= -0.5)
            & (pts[:, 1] <= h - 0.5)
        )
        if np.count_nonzero(keep) < 3:
            raise ValueError(
                f"the guided prior needs at least 3 sparse points with finite z > 0 inside the "
                f"{w}x{h} image, got {int(np.count_nonzero(keep))} of {zz.size}"
            )
        pts = pts[keep]
        pts[:, 0] = np.clip(pts[:, 0], 0.0, w - 1.0)
        pts[:, 1] = np.clip(pts[:, 1], 0.0, h - 1.0)
        return pts, 1.0 / zz[keep]

    def _cell(self, h: int, w: int, n_pts: int) -> int:
        if self.cell_px is not None:
            cell = self.cell_px
        else:
            # 2.5 nodes per sample spacing: enough to bend between samples and to place an edge
            # to within a fraction of the spacing, while the solve scales with N, not H * W.
            # (Denser grids were no more accurate in tests, only slower.)
            cell = max(1, round(np.sqrt(h * w / n_pts) / NODES_PER_SPACING))
        return max(cell, int(np.ceil(np.sqrt(h * w / self.max_nodes))))

    # ---- main ----------------------------------------------------------------------------

    def predict(
        self,
        image_rgb: NDArray[Any],
        sparse_xy: NDArray[np.floating[Any]] | None = None,
        sparse_z: NDArray[np.floating[Any]] | None = None,
    ) -> FloatImage:
        """(H, W) float32 metric inverse depth (1/m) through the sparse points.

        Raises:
            ValueError: no sparse points, mismatched shapes, or fewer than 3 usable points.
        """
        import cv2

        t0 = time.perf_counter()
        rgb = _rgb_float01(image_rgb)
        h, w = rgb.shape[:2]
        xy, d = self._points(sparse_xy, sparse_z, h, w)
        cell = self._cell(h, w, d.size)
        guide = cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab)
        if self.guide_blur_px > 0:
            # A pixel-scale blur keeps sensor noise out of the affinities; edges stay sharp.
            guide = cv2.GaussianBlur(guide, (0, 0), self.guide_blur_px)
        # Nodes at pixel (i * cell, j * cell); the last row/column may lie just past the image.
        hc, wc = -(-h // cell) + 1, -(-w // cell) + 1
        node_y = np.minimum(np.arange(hc) * cell, h - 1)
        node_x = np.minimum(np.arange(wc) * cell, w - 1)
        node_lab = guide[node_y][:, node_x].astype(np.float64)
        inv2s = 1.0 / (2.0 * self.sigma_color**2)
        aff_x = np.exp(-np.sum(np.diff(node_lab, axis=1) ** 2, axis=-1) * inv2s)
        aff_y = np.exp(-np.sum(np.diff(node_lab, axis=0) ** 2, axis=-1) * inv2s)
        t1 = time.perf_counter()

        terms = self._smoothness_terms(aff_x, aff_y)
        sample_lab = guide[np.rint(xy[:, 1]).astype(int), np.rint(xy[:, 0]).astype(int)]
        interp = self._sample_matrix(xy, cell, node_lab, sample_lab, inv2s)
        t2 = time.perf_counter()
        flat, robust_x, robust_y = self._solve(terms, interp, d)
        grid = flat.reshape(hc, wc)
        t3 = time.perf_counter()
        grad_x, grad_y = self._node_gradients(
            grid, aff_x * robust_x.reshape(aff_x.shape), aff_y * robust_y.reshape(aff_y.shape)
        )
        out = self._upsample(guide, grid, grad_x, grad_y, node_lab, cell, (h, w), inv2s)
        np.clip(out, 0.5 * d.min(), 2.0 * d.max(), out=out)
        t4 = time.perf_counter()
        self.last_info = {
            "cell_px": float(cell),
            "nodes": float(hc * wc),
            "points": float(d.size),
            "t_guide_s": t1 - t0,
            "t_build_s": t2 - t1,
            "t_solve_s": t3 - t2,
            "t_upsample_s": t4 - t3,
            "t_total_s": t4 - t0,
        }
        return out

    def _smoothness_terms(
        self, aff_x: NDArray[np.float64], aff_y: NDArray[np.float64]
    ) -> list[tuple[Any, NDArray[np.float64], int]]:
        """``(operator, weight, order)`` of every smoothness term, before robust re-weighting."""
        hc, wc = aff_y.shape[0] + 1, aff_x.shape[1] + 1
        n = hc * wc
        idx = np.arange(n).reshape(hc, wc)
        lam = self.smoothness
        terms: list[tuple[Any, NDArray[np.float64], int]] = []
        # Second differences: a triple (or 2x2 square) is weighted by the product of the
        # affinities it spans, so any term that straddles a colour edge drops out.
        if wc >= 3:
            cols = [idx[:, :-2].ravel(), idx[:, 1:-1].ravel(), idx[:, 2:].ravel()]
            weight = lam * (aff_x[:, :-1] * aff_x[:, 1:]).ravel()
            terms.append((_diff_operator(cols, (1.0, -2.0, 1.0), n), weight, 2))
        if hc >= 3:
            cols = [idx[:-2].ravel(), idx[1:-1].ravel(), idx[2:].ravel()]
            weight = lam * (aff_y[:-1] * aff_y[1:]).ravel()
            terms.append((_diff_operator(cols, (1.0, -2.0, 1.0), n), weight, 2))
        cols = [idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel()]
        cols.append(idx[1:, 1:].ravel())
        cross = aff_x[:-1] * aff_x[1:] * aff_y[:, :-1] * aff_y[:, 1:]
        # Thin plate: u_xx^2 + 2 u_xy^2 + u_yy^2.
        terms.append(
            (_diff_operator(cols, (1.0, -1.0, -1.0, 1.0), n), 2.0 * lam * cross.ravel(), 2)
        )
        # First differences, weak and with a floor: a region sealed off by edges, or one without
        # samples, still gets a (flat) value instead of making the system singular. Kept last,
        # x then y: _solve returns their robust weights for the upsampling gradients.
        first = 1e-3 * lam
        cols = [idx[:, :-1].ravel(), idx[:, 1:].ravel()]
        terms.append((_diff_operator(cols, (-1.0, 1.0), n), first * (aff_x.ravel() + 0.01), 1))
        cols = [idx[:-1].ravel(), idx[1:].ravel()]
        terms.append((_diff_operator(cols, (-1.0, 1.0), n), first * (aff_y.ravel() + 0.01), 1))
        return terms

    @staticmethod
    def _sample_matrix(
        xy: NDArray[np.float64],
        cell: int,
        node_lab: NDArray[np.float64],
        sample_lab: NDArray[np.float32],
        inv2s: float,
    ) -> Any:
        import scipy.sparse as sp

        hc, wc = node_lab.shape[:2]
        gx, gy = xy[:, 0] / cell, xy[:, 1] / cell
        x0 = np.minimum(np.floor(gx).astype(np.int64), wc - 2)
        y0 = np.minimum(np.floor(gy).astype(np.int64), hc - 2)
        tx, ty = gx - x0, gy - y0
        cols = np.stack(
            [y0 * wc + x0, y0 * wc + x0 + 1, (y0 + 1) * wc + x0, (y0 + 1) * wc + x0 + 1], axis=1
        )
        vals = np.stack([(1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty], axis=1)
        colour = node_lab.reshape(-1, 3)[cols] - sample_lab[:, None, :]
        vals = vals * (np.exp(-np.sum(colour**2, axis=-1) * inv2s) + 1e-3)
        vals /= vals.sum(axis=1, keepdims=True)
        n_pts = xy.shape[0]
        return sp.csr_matrix(
            (vals.ravel(), (np.repeat(np.arange(n_pts), 4), cols.ravel())), shape=(n_pts, hc * wc)
        )

    def _solve(
        self,
        terms: list[tuple[Any, NDArray[np.float64], int]],
        interp: Any,
        d: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Grid values and the robust weights of the x and y first differences.

        Iteratively re-weighted least squares (Cauchy weights): samples far from the surface
        lose their pull, and smoothness terms whose differences are far above what a smooth
        surface shows (``break_threshold`` x median inverse depth) are relaxed, so a depth jump
        that the colours do not show is not smeared over its surroundings.
        """
        import scipy.sparse as sp
        from scipy.sparse.linalg import splu

        level = float(np.median(d))
        data_w = np.ones_like(d)
        robust = [np.ones_like(weight) for _, weight, _ in terms]
        u = np.zeros(interp.shape[1])
        for step in range(self.robust_iters + 1):
            a = interp.T @ sp.diags(data_w) @ interp
            for (op, weight, _), r in zip(terms, robust, strict=True):
                a = a + op.T @ sp.diags(weight * r) @ op
            # The system is symmetric positive definite: symmetric ordering and no pivoting keep
            # the factor sparse (SuperLU's default partial pivoting can fill it 100-fold).
            lu = splu(
                a.tocsc(),
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
            u = lu.solve(interp.T @ (data_w * d))
            if step == self.robust_iters:
                break
            res = interp @ u - d
            scale = max(1.4826 * float(np.median(np.abs(res - np.median(res)))), 1e-3 * level)
            data_w = 1.0 / (1.0 + (res / (3.0 * scale)) ** 2)
            for i, (op, _, order) in enumerate(terms):
                # First differences are large on any steep plane; only jumps should relax them.
                c = self.break_threshold * level * (1.0 if order == 2 else 4.0)
                robust[i] = 1.0 / (1.0 + ((op @ u) / c) ** 2)
        return u, robust[-2], robust[-1]

    @staticmethod
    def _node_gradients(
        grid: NDArray[np.float64], aff_x: NDArray[np.float64], aff_y: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Per-node gradient (per node step): differences to each side, weighted by affinity.

        Next to an edge only the same-side difference counts, so the Taylor extrapolation in
        the upsampling continues each surface rather than the jump.
        """
        out = []
        for axis, aff in ((1, aff_x), (0, aff_y)):
            diff = np.diff(grid, axis=axis) * aff
            num = np.zeros_like(grid)
            den = np.zeros_like(grid)
            lo = [slice(None)] * 2
            hi = [slice(None)] * 2
            lo[axis], hi[axis] = slice(None, -1), slice(1, None)
            for sl in (tuple(lo), tuple(hi)):
                num[sl] += diff
                den[sl] += aff
            out.append(num / np.maximum(den, 1e-12))
        return out[0], out[1]

    @staticmethod
    def _upsample(
        guide: FloatImage,
        grid: NDArray[np.float64],
        grad_x: NDArray[np.float64],
        grad_y: NDArray[np.float64],
        node_lab: NDArray[np.float64],
        cell: int,
        shape: tuple[int, int],
        inv2s: float,
    ) -> FloatImage:
        """Joint-bilateral upsampling with Taylor-extrapolated node values, block-vectorised.

        Pixel (i * cell + a, j * cell + b) lies in block (i, j) between nodes i, i + 1 and j,
        j + 1; its 4x4 support is nodes i - 1 .. i + 2 (and the same for j), with a tent of
        radius 2 node steps as spatial weight. Blocks are processed a few rows at a time so the
        temporaries stay in cache.
        """
        h, w = shape
        hc, wc = grid.shape
        hb, wb = hc - 1, wc - 1
        big_h, big_w = hb * cell, wb * cell
        scale = np.float32(np.sqrt(inv2s))
        lab = np.empty((big_h, big_w, 3), np.float32)
        lab[:h, :w] = guide
        lab[h:, :w] = guide[h - 1 : h]
        lab[:, w:] = lab[:, w - 1 : w]
        lab *= scale
        lab = lab.reshape(hb, cell, wb, cell, 3)

        def pad(a: NDArray[Any]) -> NDArray[np.float32]:
            widths = ((1, 2), (1, 2)) + ((0, 0),) * (a.ndim - 2)
            return np.pad(a, widths, mode="edge").astype(np.float32)

        vals, gxs, gys = pad(grid), pad(grad_x), pad(grad_y)
        cols = pad(node_lab * scale)
        valid = np.zeros(vals.shape, np.float32)
        valid[1 : 1 + hc, 1 : 1 + wc] = 1.0
        frac = np.arange(cell, dtype=np.float32) / np.float32(cell)
        offsets = (-1, 0, 1, 2)
        tent = {
            o: np.maximum(0.0, 1.0 - np.abs(o - frac) / 2.0).astype(np.float32) for o in offsets
        }
        out = np.empty((hb, cell, wb, cell), np.float32)
        rows_per_chunk = max(1, (1 << 18) // (cell * cell * wb))  # ~1 MB per temporary

        def rows(r0: int) -> None:
            r1 = min(hb, r0 + rows_per_chunk)
            pix = lab[r0:r1]
            num = np.zeros(pix.shape[:4], np.float32)
            den = np.zeros_like(num)
            dist2 = np.empty_like(num)
            tmp = np.empty_like(num)
            for di in offsets:
                for dj in offsets:
                    sl = (slice(1 + di + r0, 1 + di + r1), slice(1 + dj, 1 + dj + wb))
                    node = cols[sl][:, None, :, None, :]
                    np.subtract(pix[..., 0], node[..., 0], out=tmp)
                    np.multiply(tmp, tmp, out=dist2)
                    for c in (1, 2):
                        np.subtract(pix[..., c], node[..., c], out=tmp)
                        tmp *= tmp
                        dist2 += tmp
                    np.negative(dist2, out=dist2)
                    np.exp(dist2, out=tmp)
                    # The small constant keeps a pixel unlike every node at a spatial average.
                    tmp += np.float32(1e-3)
                    spatial = tent[di][:, None] * tent[dj][None, :]
                    tmp *= spatial[None, :, None, :] * valid[sl][:, None, :, None]
                    den += tmp
                    value = (
                        vals[sl][:, None, :, None]
                        + gxs[sl][:, None, :, None] * (frac - dj)[None, None, None, :]
                        + gys[sl][:, None, :, None] * (frac - di)[None, :, None, None]
                    )
                    tmp *= value
                    num += tmp
            np.divide(num, den, out=out[r0:r1])

        # numpy releases the GIL in these element-wise loops, so chunks run in parallel.
        with ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1))) as pool:
            list(pool.map(rows, range(0, hb, rows_per_chunk)))
        return np.ascontiguousarray(out.reshape(big_h, big_w)[:h, :w])


# --------------------------------------------------------------------------------------------
# Factory
# --------------------------------------------------------------------------------------------


class PriorFallbackWarning(UserWarning):
    """``make_prior("auto")`` fell back to the guided prior (the message says why)."""


def _parameters(cls: type) -> set[str]:
    return set(inspect.signature(cls.__init__).parameters) - {"self"}


def make_prior(name: str, **options: Any) -> RelativeDepthPrior:
    """A prior by name: "depth-anything", "guided", "onnx" or "auto".

    Options go to the prior's constructor ("onnx": ``model="path/to/model.onnx"``, ``output``,
    ``input_size``, ``device``, ... of :class:`~plenodepth.dense.onnx_prior.OnnxDepthPrior`).
    For "auto", options of either class are accepted (each goes to the class that takes it);
    Depth Anything is loaded with ``local_files_only=True`` unless given, so "auto" never waits
    on the network, and on a :class:`ModelError` the guided prior is returned with a
    :class:`PriorFallbackWarning`.
    """
    key = name.strip().lower().replace("_", "-")
    if key == "depth-anything":
        return DepthAnythingPrior(**options)
    if key == "guided":
        return GuidedPrior(**options)
    if key == "onnx":
        from .onnx_prior import OnnxDepthPrior  # imports this module: not at the top

        return OnnxDepthPrior(**options)
    if key != "auto":
        raise ValueError(f"unknown prior {name!r}; choose one of {', '.join(PRIOR_NAMES)}")
    da_names, guided_names = _parameters(DepthAnythingPrior), _parameters(GuidedPrior)
    unknown = sorted(set(options) - da_names - guided_names)
    if unknown:
        raise TypeError(f"make_prior('auto') got unknown option(s) {unknown}")
    da_opts = {k: v for k, v in options.items() if k in da_names}
    da_opts.setdefault("local_files_only", True)
    try:
        return DepthAnythingPrior(**da_opts)
    except ModelError as err:
        warnings.warn(
            f"prior 'auto': using the guided prior (no weights needed) because {err}",
            PriorFallbackWarning,
            stacklevel=2,
        )
    return GuidedPrior(**{k: v for k, v in options.items() if k in guided_names})
