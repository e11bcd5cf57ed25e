"""The Microlens Depth Network: one flower stack in, a 23x23 metric depth map out.

Architecture (the paper's "Implementation Details"): an encoder of five 2-D convolution +
batch-norm + ReLU layers, a bottleneck MLP of three fully connected layers, and a decoder of five
transposed convolutions mirroring the encoder, the last giving one depth channel at the input
resolution. The sparse depth of a lens is the prediction at the centre pixel.

Widths are not in the paper. Spatial sizes for S = 23: 23 -> 12 -> 12 -> 6 -> 6 -> 3 (strides
2, 1, 2, 1, 2) and back. ``"paper"`` is a GPU-sized preset; ``"cpu"`` is the shipped default,
about 4x cheaper, chosen so inference runs well past 2,000 stacks/s on two CPU cores.

Output parameterisation: the last layer predicts a normalised value ``t`` and the depth is
``z = exp(log_z_mean + log_z_std * t)`` (``depth_space="log"``, default), or
``z = 1 / (inv_mean + inv_std * t)`` (``"inverse"``), or ``z = z_mean + z_std * t``
(``"metres"``, the paper's). Log depth keeps relative errors even over 0.3-2 m and cannot go
negative.

Target (``target``): ``"metric"`` networks (the paper's, and ``mdn-r5-like``) predict depth in
metres, which holds for the training camera's optics only; ``"apparent"`` networks predict the
apparent virtual depth ``q`` (baseline / disparity of the canonical stack,
:func:`plenodepth.optics.apparent_from_image_distance`), which no camera's optics enter, and
inference turns it into metres with the capture's own camera (:mod:`plenodepth.sparse.target`).
"Depth" in the methods below is the target quantity: metres or ``q``.

Uncertainty (beyond the paper, ``uncertainty=True``): the decoder's last layer gives a second
channel, the log of a Laplace scale ``b`` of ``t``, trained by the Laplace negative
log-likelihood (:func:`plenodepth.sparse.losses.laplace_nll`). ``b`` is the expected absolute
error of ``t``, so the network says which lenses it cannot read (weak texture, occlusion edges,
blur) and the sparse filter can drop them; see :meth:`MicrolensDepthNet.relative_uncertainty`.

"Parallel encoders" (the paper's ablation): each member crop of the stack goes through its own
(or one shared) small encoder; the features are concatenated and fused in the bottleneck MLP.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any, Literal

import torch
from torch import nn

DepthSpace = Literal["log", "inverse", "metres"]

_STRIDES = (2, 1, 2, 1, 2)
#: Range of the predicted log Laplace scale (normalised units): keeps the likelihood finite.
LOG_SCALE_MIN, LOG_SCALE_MAX = -7.0, 3.0
#: Spread floor of the per-stack input standardisation (unit-range colours): a flat stack is
#: not blown up into noise.
STACK_NORM_EPS = 0.02
#: Initial Laplace scale of a fresh uncertainty channel (normalised units).
INITIAL_SCALE = 0.3


@dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of a :class:`MicrolensDepthNet` (stored in the model card)."""

    rings: int = 1
    size: int = 23
    widths: tuple[int, int, int, int, int] = (32, 32, 64, 64, 96)
    mlp_hidden: tuple[int, int] = (256, 128)
    parallel_encoders: Literal["none", "shared", "separate"] = "none"
    depth_space: DepthSpace = "log"
    # Normalisation of the target in depth_space (set from the training data).
    target_mean: float = 0.0
    target_std: float = 1.0
    # "sweep" prepends a fixed plane-sweep cost volume (plenodepth.sparse.sweep_features; beyond
    # the paper). Its geometry comes from the training lattice and optics (set by the trainer).
    front_end: Literal["none", "sweep"] = "none"
    sweep_hypotheses: int = 24
    sweep_offsets_px: tuple[tuple[float, float], ...] = ()
    sweep_factors: tuple[float, ...] = ()
    # A second output channel: log Laplace scale of the normalised depth (see module docs).
    uncertainty: bool = False
    # "stack": each stack is standardised (zero mean, unit spread over all its pixels) before
    # the encoder, so gain, exposure and vignetting residue need not be learned (beyond the paper).
    input_norm: Literal["none", "stack"] = "none"
    # What the network predicts (plenodepth.sparse.target): "metric" depth in metres (the
    # paper's; valid for the training camera only) or "apparent" virtual depth, baseline /
    # disparity of the canonical stack, which no camera's optics enter; inference turns it into
    # metres with the capture's own Camera.
    target: Literal["metric", "apparent"] = "metric"

    def __post_init__(self) -> None:
        if self.rings not in (0, 1, 2):
            raise ValueError(f"rings must be 0, 1 or 2, got {self.rings}")
        if self.size != 23:
            # The stride pattern is laid out for the paper's 23 px crops.
            raise ValueError(f"only 23 px flower stacks are supported, got {self.size}")
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        object.__setattr__(self, "mlp_hidden", tuple(int(w) for w in self.mlp_hidden))
        object.__setattr__(
            self, "sweep_offsets_px", tuple((float(a), float(b)) for a, b in self.sweep_offsets_px)
        )
        object.__setattr__(self, "sweep_factors", tuple(float(f) for f in self.sweep_factors))
        if self.target not in ("metric", "apparent"):
            raise ValueError(f"target must be metric or apparent, got {self.target!r}")
        if self.input_norm not in ("none", "stack"):
            raise ValueError(f"input_norm must be none or stack, got {self.input_norm!r}")
        if self.front_end not in ("none", "sweep"):
            raise ValueError(f"front_end must be none or sweep, got {self.front_end!r}")
        if self.front_end == "sweep" and (self.rings == 0 or self.parallel_encoders != "none"):
            raise ValueError("the sweep front end needs rings >= 1 and a single encoder")

    @property
    def n_members(self) -> int:
        return (1, 7, 19)[self.rings]

    @property
    def out_channels(self) -> int:
        """Decoder output channels: the depth, plus its log scale with ``uncertainty``."""
        return 2 if self.uncertainty else 1

    @property
    def in_channels(self) -> int:
        """Channels of the input stack (3 per member)."""
        return 3 * self.n_members

    @property
    def encoder_channels(self) -> int:
        """Channels the encoder reads: the stack, plus the cost volume with a sweep front end."""
        return self.in_channels + (self.sweep_hypotheses if self.front_end == "sweep" else 0)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> ModelConfig:
        """``"cpu"`` (shipped default), ``"paper"`` (wider, for GPUs) or ``"tiny"`` (tests)."""
        presets = {
            "cpu": cls(),
            "paper": cls(widths=(64, 64, 128, 128, 256), mlp_hidden=(512, 256)),
            "tiny": cls(widths=(8, 8, 16, 16, 16), mlp_hidden=(32, 16)),
        }
        if name not in presets:
            raise ValueError(f"unknown model preset {name!r}; choose {', '.join(presets)}")
        return replace(presets[name], **overrides)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["widths"] = list(self.widths)
        d["mlp_hidden"] = list(self.mlp_hidden)
        d["sweep_offsets_px"] = [list(o) for o in self.sweep_offsets_px]
        d["sweep_factors"] = list(self.sweep_factors)
        if self.target == "metric":  # cards of metric networks stay as they were written
            del d["target"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        d = dict(d)
        d["widths"] = tuple(d["widths"])
        d["mlp_hidden"] = tuple(d["mlp_hidden"])
        d["sweep_offsets_px"] = tuple(tuple(o) for o in d.get("sweep_offsets_px", ()))
        d["sweep_factors"] = tuple(d.get("sweep_factors", ()))
        d["uncertainty"] = bool(d.get("uncertainty", False))
        d["input_norm"] = d.get("input_norm", "none")
        d["target"] = d.get("target", "metric")  # cards from before the any-camera network
        return cls(**d)


def _conv(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def _deconv(cin: int, cout: int, stride: int, output_padding: int, last: bool) -> nn.Module:
    layer = nn.ConvTranspose2d(
        cin, cout, 3, stride=stride, padding=1, output_padding=output_padding, bias=last
    )
    if last:
        return layer
    return nn.Sequential(layer, nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _encoder(cin: int, widths: tuple[int, ...]) -> nn.Sequential:
    layers, c = [], cin
    for w, s in zip(widths, _STRIDES, strict=True):
        layers.append(_conv(c, w, s))
        c = w
    return nn.Sequential(*layers)


def _spatial_sizes(size: int) -> list[int]:
    sizes = [size]
    for s in _STRIDES:
        sizes.append((sizes[-1] - 1) // s + 1)
    return sizes


class MicrolensDepthNet(nn.Module):
    """Encoder - MLP bottleneck - decoder over ``(N, 3 * members, 23, 23)`` flower stacks."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        w = config.widths
        sizes = _spatial_sizes(config.size)  # [23, 12, 12, 6, 6, 3]
        self.bottom = sizes[-1]
        members = config.n_members
        self.sweep: nn.Module | None = None
        if config.front_end == "sweep":
            from .sweep_features import SweepFrontEnd

            if len(config.sweep_factors) != config.sweep_hypotheses or len(
                config.sweep_offsets_px
            ) != members - 1:
                raise ValueError("sweep front end without its geometry; train it with plenodepth")
            self.sweep = SweepFrontEnd(config.sweep_offsets_px, config.sweep_factors, config.size)
        if config.parallel_encoders == "none":
            self.encoder = _encoder(config.encoder_channels, w)
            enc_channels = w[-1]
        else:
            # Narrower per-member encoders so the ablation has a comparable budget.
            pw = tuple(max(4, x // 2) for x in w)
            n_enc = 1 if config.parallel_encoders == "shared" else members
            self.encoders = nn.ModuleList(_encoder(3, pw) for _ in range(n_enc))
            enc_channels = pw[-1] * members
        flat = enc_channels * self.bottom**2
        h1, h2 = config.mlp_hidden
        self.enc_channels = enc_channels
        self.mlp = nn.Sequential(
            nn.Linear(flat, h1),
            nn.ReLU(inplace=True),
            nn.Linear(h1, h2),
            nn.ReLU(inplace=True),
            nn.Linear(h2, w[-1] * self.bottom**2),
            nn.ReLU(inplace=True),
        )
        dec_in = list(reversed(w))  # e.g. 96, 64, 64, 32, 32
        dec_out = dec_in[1:] + [config.out_channels]
        layers = []
        for i, s in enumerate(reversed(_STRIDES)):
            src, dst = sizes[len(_STRIDES) - i], sizes[len(_STRIDES) - i - 1]
            pad = dst - ((src - 1) * s - 2 + 3)
            layers.append(_deconv(dec_in[i], dec_out[i], s, pad, last=i == len(_STRIDES) - 1))
        self.decoder = nn.Sequential(*layers)

    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        cost = self.sweep(x) if self.sweep is not None else None  # reads the raw [0, 1] stack
        fast = self._fast_inference() and cost is None and self.config.parallel_encoders == "none"
        if fast:
            return self._encode_fast(x)
        if self.config.input_norm == "stack":
            std, mean = torch.std_mean(x, dim=(1, 2, 3), keepdim=True)
            scale = 1.0 / (std + STACK_NORM_EPS)
            x = (x - mean) * scale
        if cost is not None:
            x = torch.cat([x, cost], dim=1)
        if self.config.parallel_encoders == "none":
            return self.encoder(x)
        crops = x.unflatten(1, (self.config.n_members, 3))
        feats = [
            self.encoders[0 if len(self.encoders) == 1 else k](crops[:, k])
            for k in range(self.config.n_members)
        ]
        return torch.cat(feats, dim=1)

    def _encode_fast(self, x: torch.Tensor) -> torch.Tensor:
        """Inference encoder: batch norm folded into the convolutions, channels-last memory
        (about 20 % faster in oneDNN here), the stack standardisation folded into the first
        convolution; the same map as the modules to float rounding.

        Standardising is affine per stack and the first convolution linear, so
        ``conv((x - m) s) = s conv(x) - s m conv(1)``, where ``conv(1)``, the response to a
        constant stack (zero padding included), is cached with the folded weights: the
        21-channel input is never rewritten. Mean and spread come from one sum and one norm
        per stack (float64 where they cancel); a channels-last input (``StackBatch`` built
        with ``channels_last=True``) is read in place.
        """
        layers = self._folded_encoder()
        x = x.contiguous(memory_format=torch.channels_last)
        conv = torch.nn.functional.conv2d
        w, b, stride = layers[0]
        if self.config.input_norm == "stack":
            flat = x.permute(0, 2, 3, 1).reshape(len(x), -1)  # a view of channels-last memory
            n = flat.shape[1]
            total = flat.sum(dim=1).double()
            squares = torch.linalg.vector_norm(flat, dim=1).double().square()
            mean = total / n
            var = ((squares - total * mean) / (n - 1)).clamp_min(0.0)
            scale = (1.0 / (var.sqrt() + STACK_NORM_EPS)).float().view(-1, 1, 1, 1)
            shift = (mean.float().view(-1, 1, 1, 1) * scale) * self._constant_response()
            y = conv(x, w, None, stride=stride, padding=1)
            y.mul_(scale).sub_(shift).add_(b.view(1, -1, 1, 1))
        else:
            y = conv(x, w, b, stride=stride, padding=1)
        x = torch.relu_(y)
        for w, b, stride in layers[1:]:
            x = torch.relu_(conv(x, w, b, stride=stride, padding=1))
        return x

    def _constant_response(self) -> torch.Tensor:
        """The folded first convolution (no bias) of a stack of ones, ``(1, C, h, w)``."""
        layers = self._folded_encoder()
        cached = getattr(self, "_ones_cache", None)
        if cached is not None and cached[0] is layers:
            return cached[1]
        w, _, stride = layers[0]
        size = self.config.size
        ones = torch.ones(1, w.shape[1], size, size, dtype=w.dtype, device=w.device)
        with torch.no_grad():
            response = torch.nn.functional.conv2d(ones, w, None, stride=stride, padding=1)
        self._ones_cache = (layers, response)
        return response

    def forward_normalised(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised prediction ``(N, C, S, S)`` (what the loss sees): channel 0 is ``t``;
        with ``uncertainty``, channel 1 is the log Laplace scale of ``t``."""
        f = self._encode(x).flatten(1)
        f = self.mlp(f).view(-1, self.config.widths[-1], self.bottom, self.bottom)
        return self.decoder(f)

    def to_depth(self, t: torch.Tensor) -> torch.Tensor:
        """Map a normalised prediction to the target quantity (metres, or ``q``)."""
        c = self.config
        u = c.target_mean + c.target_std * t
        if c.depth_space == "log":
            return torch.exp(u)
        if c.depth_space == "inverse":
            return 1.0 / u.clamp_min(1e-3)  # 1e-3 /m = 1 km: beyond any plenoptic range
        return u

    def relative_uncertainty(self, t: torch.Tensor, log_scale: torch.Tensor) -> torch.Tensor:
        """Expected absolute relative depth error ``E|dz| / z`` from a normalised prediction
        ``t`` and its log Laplace scale (first order in the scale)."""
        c = self.config
        b = torch.exp(log_scale.clamp(LOG_SCALE_MIN, LOG_SCALE_MAX)) * c.target_std
        if c.depth_space == "log":
            return b
        z = self.to_depth(t)
        if c.depth_space == "inverse":
            return b * z  # dz / z = z d(1/z)
        return b / z.clamp_min(1e-6)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Depth map in metres, ``(N, 1, S, S)``."""
        return self.to_depth(self.forward_normalised(x)[:, :1])

    def centre_depth(self, x: torch.Tensor) -> torch.Tensor:
        """Sparse depth of each stack's centre lens, ``(N,)`` metres."""
        return self.centre_prediction(x)[0]

    def _fast_inference(self) -> bool:
        """Folded batch norm and centre-only decoding apply in eval mode without autograd: the
        folded tensors are detached, so a graph through them would not reach the weights."""
        return not self.training and not torch.is_grad_enabled()

    def _cache_key(self, module: nn.Module) -> tuple[object, ...]:
        """Changes when a weight or statistic of ``module`` does, or the inference mode."""
        tensors = [*module.parameters(), *module.buffers()]
        return (torch.is_inference_mode_enabled(), *((t.data_ptr(), t._version) for t in tensors))

    def _folded_encoder(self) -> list[tuple[torch.Tensor, torch.Tensor, int]]:
        """``(weight, bias, stride)`` of each encoder layer with its batch norm folded in
        (eval-mode statistics); cached until a weight or statistic changes."""
        key = self._cache_key(self.encoder)
        cached = getattr(self, "_encoder_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        layers = []
        with torch.no_grad():
            for block in self.encoder:
                conv, bn = block[0], block[1]
                scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                weight = (conv.weight * scale.view(-1, 1, 1, 1)).contiguous(
                    memory_format=torch.channels_last
                )
                layers.append((weight, bn.bias - bn.running_mean * scale, conv.stride[0]))
        self._encoder_cache = (key, layers)
        return layers

    def _centre_windows(self) -> list[tuple[int, int, int, int]]:
        """Per decoder layer: the input rows ``lo..hi`` that reach the centre output pixel and
        the output rows ``olo..ohi`` the next layer needs (same for columns).

        A 3x3 transposed convolution of stride ``s`` and padding 1 sends input row ``i`` to
        output rows ``i s - 1 + k``, ``k = 0, 1, 2``; walking back from the centre pixel gives a
        window of 1-3 rows per layer.
        """
        sizes = _spatial_sizes(self.config.size)
        strides = tuple(reversed(_STRIDES))
        n = len(strides)
        c = self.config.size // 2
        need = (c, c)
        windows = []
        for i in reversed(range(n)):
            s, in_size = strides[i], sizes[n - i]
            lo = max(0, -(-(need[0] + 1 - 2) // s))
            hi = min(in_size - 1, (need[1] + 1) // s)
            windows.append((lo, hi, need[0], need[1]))
            need = (lo, hi)
        return windows[::-1]

    def _centre_maps(self) -> list[tuple[torch.Tensor, torch.Tensor, bool]]:
        """Each decoder layer restricted to the centre pixel's cone as one affine map
        ``(M, b, relu)`` between flattened ``(C, rows, cols)`` windows, batch norm folded in.

        ``M`` is the transposed convolution's matrix on its input window: each kernel tap's
        ``(in, out)`` weight block placed where that tap sends an input pixel (input row ``i``
        to output row ``i s - 1 + k``, padding 1), for the output rows the next layer reads; the
        same map as applying the layer to the unit basis, built without running it. A 3 x 3
        transposed convolution on a 2-5 pixel window is a poor fit for oneDNN (about 1 GFLOP/s
        here); one matrix product per layer runs at BLAS speed (per-tap products of only the
        nonzero blocks, a quarter of the multiply-adds, measured twice as slow). Cached until a
        weight or a batch-norm statistic changes.
        """
        key = self._cache_key(self.decoder)
        cached = getattr(self, "_centre_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        strides = tuple(reversed(_STRIDES))
        maps = []
        with torch.no_grad():
            for i, (lo, hi, olo, ohi) in enumerate(self._centre_windows()):
                layer = self.decoder[i]
                conv = layer if isinstance(layer, nn.ConvTranspose2d) else layer[0]
                s, n_in, n_out = strides[i], hi - lo + 1, ohi - olo + 1
                weight = conv.weight  # (in, out, 3, 3)
                y = weight.new_zeros(weight.shape[0], n_in, n_in, weight.shape[1], n_out, n_out)
                land = [(a, k, (lo + a) * s - 1 + k - olo) for a in range(n_in) for k in range(3)]
                land = [(a, k, o) for a, k, o in land if 0 <= o < n_out]
                for a, ky, oy in land:
                    for b, kx, ox in land:
                        y[:, a, b, :, oy, ox] += weight[:, :, ky, kx]
                y = y.flatten(0, 2)
                bias = conv.bias if conv.bias is not None else torch.zeros_like(y[0, :, 0, 0])
                if isinstance(layer, nn.ConvTranspose2d):
                    scale, shift, relu = torch.ones_like(bias), bias, False
                else:
                    bn = layer[1]
                    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                    shift = (bias - bn.running_mean) * scale + bn.bias
                    relu = True
                m = (y * scale.view(1, -1, 1, 1)).flatten(1)
                b_vec = shift.repeat_interleave(n_out * n_out)
                maps.append((m.contiguous(), b_vec, relu))
        self._centre_cache = (key, maps)
        return maps

    def _decode_centre(self, f: torch.Tensor) -> torch.Tensor:
        """The decoder's output at the centre pixel only, ``(N, C)``: the decoder restricted to
        the rows and columns that reach that pixel (:meth:`_centre_maps`; the full 23 x 23 map
        costs about 40 % of a stack's FLOPs, and inference reads one pixel of it)."""
        lo0, hi0 = self._centre_windows()[0][:2]
        x = f[:, :, lo0 : hi0 + 1, lo0 : hi0 + 1].flatten(1)
        for m, b, relu in self._centre_maps():
            x = torch.addmm(b, x, m)
            if relu:
                x = torch.relu_(x)
        return x

    def centre_prediction(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Centre-lens depth ``(N,)`` metres and, with ``uncertainty``, its relative
        uncertainty ``(N,)`` (:meth:`relative_uncertainty`); None without.

        In eval mode without autograd only the centre pixel is decoded
        (:meth:`_decode_centre`); otherwise (training: batch norm needs the whole map) it
        decodes all of it."""
        if not self._fast_inference():
            c = self.config.size // 2
            out = self.forward_normalised(x)[:, :, c, c]
        else:
            f = self.mlp(self._encode(x).flatten(1))
            out = self._decode_centre(f.view(-1, self.config.widths[-1], self.bottom, self.bottom))
        z = self.to_depth(out[:, 0])
        if not self.config.uncertainty:
            return z, None
        return z, self.relative_uncertainty(out[:, 0], out[:, 1])


def to_target_space(z: torch.Tensor, space: DepthSpace) -> torch.Tensor:
    """Depth in metres -> the model's internal space (before normalisation)."""
    if space == "log":
        return torch.log(z.clamp_min(1e-6))
    if space == "inverse":
        return 1.0 / z.clamp_min(1e-6)
    return z


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def flops_per_stack(model: MicrolensDepthNet) -> int:
    """Multiply-accumulates x 2 for one stack, counted from the layer shapes."""
    total = 0
    size = model.config.size
    x = torch.zeros(1, model.config.in_channels, size, size)
    hooks = []

    def conv_hook(mod: nn.Module, inp: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
        nonlocal total
        if isinstance(mod, nn.Conv2d):
            k = mod.kernel_size[0] * mod.kernel_size[1] * mod.in_channels // mod.groups
            total += 2 * k * out.numel()
        elif isinstance(mod, nn.ConvTranspose2d):
            k = mod.kernel_size[0] * mod.kernel_size[1] * mod.out_channels
            total += 2 * k * inp[0].numel()
        elif isinstance(mod, nn.Linear):
            total += 2 * mod.in_features * mod.out_features

    for m in model.modules():
        if isinstance(m, nn.Conv2d | nn.ConvTranspose2d | nn.Linear):
            hooks.append(m.register_forward_hook(conv_hook))
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        model(x)
    model.train(was_training)
    for h in hooks:
        h.remove()
    return int(total)


def describe(model: MicrolensDepthNet) -> dict[str, Any]:
    """Parameters and FLOPs per stack, for the model card and the README."""
    flops = flops_per_stack(model)
    return {
        "parameters": count_parameters(model),
        "flops_per_stack": flops,
        "mflops_per_stack": round(flops / 1e6, 2),
        "config": model.config.to_dict(),
    }


def init_output_bias(model: MicrolensDepthNet) -> None:
    """Start near the mean training depth (a small last layer and a zero bias) and, with an
    uncertainty channel, at a moderate scale everywhere."""
    last = model.decoder[-1]
    assert isinstance(last, nn.ConvTranspose2d)
    with torch.no_grad():
        last.weight.mul_(0.1)
        if last.bias is not None:
            last.bias.zero_()
            if model.config.uncertainty:
                last.weight[:, 1:].zero_()
                last.bias[1:] = math.log(INITIAL_SCALE)


def with_uncertainty(model: MicrolensDepthNet) -> MicrolensDepthNet:
    """A copy of a trained depth-only network with a fresh uncertainty channel.

    Every weight is kept; the new channel starts at :data:`INITIAL_SCALE` everywhere, so the
    depth output is unchanged and fine-tuning with the Laplace loss only has to learn the scale.
    """
    if model.config.uncertainty:
        return model
    out = MicrolensDepthNet(replace(model.config, uncertainty=True))
    init_output_bias(out)
    state = out.state_dict()
    for key, value in model.state_dict().items():
        if state[key].shape == value.shape:
            state[key] = value.clone()
        elif value.ndim == 1:  # the last layer's bias (channels first)
            state[key][:1] = value
        else:  # the last layer's weight, (in, out, kh, kw): the depth channel
            state[key][:, :1] = value
    out.load_state_dict(state)
    return out.to(next(model.parameters()).device)


def retarget(model: MicrolensDepthNet, target: str, mean: float, std: float,
             slope: float, offset: float) -> MicrolensDepthNet:  # fmt: skip
    """A copy of ``model`` predicting ``target`` with normalisation ``(mean, std)``, its last
    layer changed so that the new normalised output is ``offset + slope * t`` of the old one.

    Fine-tuning a metric network into an apparent-virtual-depth one is a change of variable:
    on one camera ``log q`` is a smooth, decreasing function of ``log z``, so the affine map
    fitted on the training targets (``slope`` < 0) starts the new network where the old one
    was, and only what is camera-specific remains to be learned. The Laplace log scale shifts
    by ``log |slope|`` (a scale of ``t`` scales by ``|slope|``).
    """
    out = MicrolensDepthNet(replace(model.config, target=target, target_mean=mean,  # type: ignore[arg-type]
                                    target_std=std))  # fmt: skip
    out.load_state_dict(model.state_dict())
    last = out.decoder[-1]
    assert isinstance(last, nn.ConvTranspose2d) and last.bias is not None
    with torch.no_grad():
        last.weight[:, :1].mul_(slope)
        last.bias[:1] = offset + slope * last.bias[:1]
        if out.config.uncertainty:
            last.bias[1:] += math.log(abs(slope))
    return out.to(next(model.parameters()).device)
