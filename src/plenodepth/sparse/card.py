"""The model card: what a ``NAME.safetensors`` network is, how it was trained and how well it did.

A card is ``NAME.json`` beside the weights. :class:`ModelCard` is its one reader: it is built by
:meth:`ModelCard.from_dict` after :func:`check_card` (types and ranges of the fields plenodepth
reads), and everything else (the loader, inference's compatibility check and filters, the
trainer, the benchmark) reads the typed fields. For code written against the JSON it is also a
read-only mapping of that JSON (``card["rings"]``, ``card.get("training")``).

Metrics: ``val_metrics`` is the best epoch on the validation split (which chose that epoch and
the default ``max_uncertainty``); ``test_metrics`` the exported model on the test split, scored
once after training. Cards written before the val split existed (the shipped ``mdn-r5-like``
among them) have only ``test_metrics``, and that split also chose the epoch:
:attr:`ModelCard.selected_on` says ``"test"`` for them.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ModelError
from ..validation import check_dict, check_float, check_int, check_version, read_json
from .model import ModelConfig

if TYPE_CHECKING:
    from ..envelope import CameraEnvelope

CARD_FORMAT = "plenodepth-model"
CARD_VERSION = 1

#: How the trainer picks a card's default ``max_uncertainty`` (recorded in every card).
MAX_UNCERTAINTY_RULE = (
    "loosest validation threshold with delta1 >= 95 %, loosened until it keeps >= 40 % of the "
    "validation lenses (plenodepth.sparse.train.calibrated_max_uncertainty)"
)

#: Model-card fields plenodepth reads, with their checks (see :func:`check_card`).
_CARD_NUMBERS = ("texture_threshold", "max_uncertainty")
_OPTICS_KEYS = ("focal_length_mm", "mla_distance_mm", "sensor_distance_mm", "pitch_mm")


def check_card(card: Any, where: str) -> dict[str, Any]:
    """Type- and range-check a model card: format, integer version, model block, thresholds."""
    if not isinstance(card, dict):
        raise ModelError(
            f"{where}: expected a JSON object (a model card), got {type(card).__name__}"
        )
    if card.get("format") != CARD_FORMAT:
        raise ModelError(f'{where}: not a plenodepth model card ("format" is not {CARD_FORMAT!r})')
    check_version(card.get("version"), where, CARD_VERSION, "model card", ModelError)
    model = card.get("model")
    check_dict(model, where, "model", ModelError)
    for key, hi in (("widths", 4096), ("mlp_hidden", 1 << 16)):
        value = model.get(key)
        if not isinstance(value, list) or not value:
            raise ModelError(f'{where}: "model.{key}" is {value!r:.40}; it must be a list of sizes')
        for v in value:
            check_int(v, where, f"model.{key}", 1, hi, ModelError)
    for key, lo, hi in (("rings", 0, 2), ("size", 3, 255)):
        if key in model:
            check_int(model[key], where, f"model.{key}", lo, hi, ModelError)
    for key in ("target_mean", "target_std"):
        if key in model:
            check_float(model[key], where, f"model.{key}", err=ModelError)
    if "rings" in card:
        check_int(card["rings"], where, "rings", 0, 2, ModelError)
    for key in _CARD_NUMBERS:
        if key in card and card[key] is not None:
            v = card[key]
            if key == "max_uncertainty" and isinstance(v, float) and v == float("inf"):
                continue
            check_float(v, where, key, 0.0, err=ModelError)
    camera = card.get("camera")
    if camera is not None:
        check_dict(camera, where, "camera", ModelError)
        for key in _OPTICS_KEYS:
            check_float(camera.get(key), where, f"camera.{key}", 0.0, err=ModelError, open_lo=True)
    if card.get("envelope") is not None:
        from ..envelope import CameraEnvelope
        from ..errors import PlenodepthError

        try:
            CameraEnvelope.from_dict(card["envelope"], f"{where}: envelope")
        except PlenodepthError as exc:
            raise ModelError(str(exc)) from None
    for key in ("val_metrics", "test_metrics", "training", "normalisation"):
        if card.get(key) is not None:
            check_dict(card[key], where, key, ModelError)
    return card


#: Card keys with a field of their own (the rest are kept verbatim in ``ModelCard.extra``).
_FIELDS = ("camera", "envelope", "rings", "size", "normalisation", "training", "selected_on",
           "val_metrics", "test_metrics", "model", "name", "texture_threshold", "max_uncertainty",
           "max_uncertainty_rule")  # fmt: skip


@dataclass(frozen=True, eq=False)
class ModelCard(Mapping[str, Any]):
    """A parsed model card (see the module docs). ``model`` is None only for the partial,
    in-memory cards of :meth:`coerce` (tests, tools); a card read from disk always has one."""

    model: ModelConfig | None = None
    rings: int | None = None
    size: int | None = None
    #: Optics of the training camera (``Camera.to_dict()``), None if unknown.
    camera: dict[str, Any] | None = None
    #: For ``target="apparent"`` networks: the range of cameras trained on
    #: (:class:`plenodepth.envelope.CameraEnvelope` as JSON), which inference checks instead of
    #: the camera identity.
    envelope: dict[str, Any] | None = None
    name: str = ""
    normalisation: dict[str, Any] | None = None
    #: Dataset, command, config, device ... of the run that wrote the card.
    training: dict[str, Any] = field(default_factory=dict)
    #: "val" (cards of this trainer), "last" (no val split: the last epoch) or None (older
    #: cards: see :attr:`selected_on`).
    selection: str | None = None
    val_metrics: dict[str, Any] | None = None
    test_metrics: dict[str, Any] | None = None
    #: Filter defaults of inference (None: the library's defaults).
    texture_threshold: float | None = None
    max_uncertainty: float | None = None
    max_uncertainty_rule: str | None = None
    #: Every other key of the JSON, kept for :meth:`to_dict`.
    extra: dict[str, Any] = field(default_factory=dict)

    # ------------------------------------------------------------------ reading
    @classmethod
    def from_dict(cls, card: Mapping[str, Any], where: str = "model card") -> ModelCard:
        """A checked card from its JSON object (:func:`check_card`); one-line ModelError."""
        d = check_card(dict(card) if isinstance(card, Mapping) else card, where)
        try:
            model = ModelConfig.from_dict(d["model"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ModelError(f'{where}: bad "model" block ({exc})') from None
        return cls._build(d, model)

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> ModelCard:
        """The card of ``path`` (a ``.safetensors`` file, its ``.json`` card or a run folder)."""
        path = Path(path)
        if path.is_dir():
            path = path / "model.safetensors"
        card_path = path.with_suffix(".json")
        if not card_path.is_file():
            raise ModelError(
                f"{card_path}: model card missing (every .safetensors needs its .json)"
            )
        return cls.from_dict(read_json(card_path, ModelError, what="model card"), str(card_path))

    @classmethod
    def coerce(cls, card: ModelCard | Mapping[str, Any] | None) -> ModelCard:
        """``card`` as a ModelCard: a ModelCard as is, a mapping (a partial, in-memory card such
        as ``{"rings": 1, "texture_threshold": 0.0}``) without the on-disk checks."""
        if isinstance(card, ModelCard):
            return card
        d = dict(card or {})
        model = d.get("model")
        cfg = ModelConfig.from_dict(model) if isinstance(model, dict) else None
        return cls._build(d, cfg)

    @classmethod
    def _build(cls, d: dict[str, Any], model: ModelConfig | None) -> ModelCard:
        def number(key: str) -> float | None:
            return None if d.get(key) is None else float(d[key])

        return cls(
            model=model,
            rings=None if d.get("rings") is None else int(d["rings"]),
            size=None if d.get("size") is None else int(d["size"]),
            camera=d.get("camera"),
            envelope=d.get("envelope"),
            name=str(d.get("name", "")),
            normalisation=d.get("normalisation"),
            training=dict(d.get("training") or {}),
            selection=d.get("selected_on"),
            val_metrics=d.get("val_metrics"),
            test_metrics=d.get("test_metrics"),
            texture_threshold=number("texture_threshold"),
            max_uncertainty=number("max_uncertainty"),
            max_uncertainty_rule=d.get("max_uncertainty_rule"),
            extra={k: v for k, v in d.items() if k not in _FIELDS and k not in ("format",
                                                                                  "version")},
        )  # fmt: skip

    # ------------------------------------------------------------------ derived
    @property
    def selected_on(self) -> str | None:
        """The split that chose the exported epoch and the default ``max_uncertainty``: "val",
        "last" (no val split: the last epoch), "test" (cards from before the val split, whose
        only metrics were on test) or None (a card with no metrics)."""
        if self.selection is not None:
            return self.selection
        return "test" if self.test_metrics is not None and self.val_metrics is None else None

    @property
    def selection_metrics(self) -> dict[str, Any] | None:
        """Metrics of the split that chose the epoch (see :attr:`selected_on`)."""
        return self.test_metrics if self.selected_on == "test" else self.val_metrics

    @property
    def uncertainty_table(self) -> list[dict[str, float]]:
        """Coverage / MARE / delta1 rows at each uncertainty threshold on the selection split
        (what ``max_uncertainty`` was calibrated on); empty without an uncertainty channel."""
        return list((self.selection_metrics or {}).get("uncertainty_filter") or [])

    @property
    def training_config(self) -> dict[str, Any]:
        """``TrainConfig`` of the run as recorded (a dict: older cards lack newer fields)."""
        return dict(self.training.get("config") or {})

    @property
    def camera_envelope(self) -> CameraEnvelope | None:
        """The parsed :attr:`envelope` (None for a card without one)."""
        from ..envelope import CameraEnvelope

        return None if self.envelope is None else CameraEnvelope.from_dict(self.envelope)

    @property
    def target(self) -> str:
        """What the network predicts: ``"metric"`` or ``"apparent"`` (see
        :mod:`plenodepth.sparse.target`)."""
        return "metric" if self.model is None else self.model.target

    # ------------------------------------------------------------------ writing
    def to_dict(self) -> dict[str, Any]:
        """The JSON object (a deep copy), ``format`` and ``version`` first."""
        d: dict[str, Any] = {"format": CARD_FORMAT, "version": CARD_VERSION}
        values = {
            "camera": self.camera, "envelope": self.envelope, "rings": self.rings,
            "size": self.size,
            "normalisation": self.normalisation, "training": self.training or None,
            "selected_on": self.selection, "val_metrics": self.val_metrics,
            "test_metrics": self.test_metrics,
            "model": None if self.model is None else self.model.to_dict(),
            "name": self.name or None,
            "texture_threshold": self.texture_threshold, "max_uncertainty": self.max_uncertainty,
            "max_uncertainty_rule": self.max_uncertainty_rule,
        }  # fmt: skip
        # test_metrics is written even when null (a run that has not reached its test yet).
        keep_null = {"test_metrics"} if self.selection is not None else set()
        for key in _FIELDS:
            if values[key] is not None or key in keep_null:
                d[key] = values[key]
        d.update(self.extra)
        return copy.deepcopy(d)

    # ------------------------------------------------------------------ mapping (read-only)
    @cached_property
    def _json(self) -> dict[str, Any]:
        return self.to_dict()

    def __getitem__(self, key: str) -> Any:
        return self._json[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._json)

    def __len__(self) -> int:
        return len(self._json)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, ModelCard):
            return self.to_dict() == other.to_dict()
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]
