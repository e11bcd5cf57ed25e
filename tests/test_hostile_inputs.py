"""Hostile-input corpus: every broken or unsafe input to every command gets one clear line.

Each case builds its broken input in its own folder, runs ``plenodepth.cli.main`` in-process and
asserts: a non-zero exit, exactly one stderr line (no traceback, no decoder warnings), the
expected words in it, and that nothing in the case folder or the shared inputs changed (nothing
left behind, nothing written outside the output, no user file touched).

The hypothesis property tests at the end mutate valid calibration.json, capture.json, model
cards and Raytrix XML files and check that the readers raise nothing but PlenodepthError.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from plenodepth.cli import main
from plenodepth.errors import PlenodepthError

DATA = Path(__file__).parent / "data"
XML = DATA / "raytrix_r12a.xml"
SIZE = (160, 160)


@dataclass(frozen=True)
class World:
    """Valid inputs shared by every case (never modified: the cases copy what they break)."""

    root: Path
    capture: Path  # a small simulated capture folder
    model: Path  # a tiny model (.safetensors + .json card)
    dataset: Path  # a small flower-stack set


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    import torch

    from plenodepth.optics import Camera
    from plenodepth.simulate import Scene, render_capture
    from plenodepth.sparse.checkpoint import save_model
    from plenodepth.sparse.model import MicrolensDepthNet, ModelConfig
    from plenodepth.stacks.dataset import BuildConfig, build_dataset

    root = tmp_path_factory.mktemp("world")
    cam = Camera.preset("r5-like").with_sensor(*SIZE)
    caps = root / "caps"
    for i in range(2):
        scene = Scene.slanted_plane(0.6 + 0.2 * i, tilt_x_deg=10.0, tilt_y_deg=35.0)
        render_capture(scene, cam, samples=2, seed=3 + i).write(caps / f"scene_{i}")
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny", target_mean=float(np.log(0.7)), target_std=0.3)
    model = root / "m.safetensors"
    card = {"camera": cam.to_dict(), "rings": 1, "texture_threshold": 0.0}
    save_model(MicrolensDepthNet(cfg).eval(), model, card)
    dataset = root / "stacks"
    build_dataset(caps, dataset, BuildConfig(test_fraction=0.5), progress=False)
    return World(root=root, capture=caps / "scene_0", model=model, dataset=dataset)


# ------------------------------------------------------------------------------ helpers
def snapshot(folder: Path) -> dict[str, tuple]:
    """Every entry under ``folder``: kind, size and modification time (links not followed)."""
    out: dict[str, tuple] = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = os.lstat(p)
            size = st.st_size if stat.S_ISREG(st.st_mode) else 0
            out[str(p.relative_to(folder))] = (stat.S_IFMT(st.st_mode), size, st.st_mtime_ns)
    return out


def copy_capture(world: World, tmp: Path, name: str = "B") -> Path:
    dst = tmp / name
    shutil.copytree(world.capture, dst)
    return dst


def edit_json(path: Path, change: Callable[[dict], object]) -> None:
    data = json.loads(path.read_text())
    result = change(data)
    path.write_text(json.dumps(data if result is None else result))


def copy_model(world: World, tmp: Path) -> Path:
    dst = tmp / "model.safetensors"
    shutil.copy(world.model, dst)
    shutil.copy(world.model.with_suffix(".json"), dst.with_suffix(".json"))
    return dst


def deep_json(depth: int = 100_000) -> str:
    return "[" * depth + "]" * depth


def make_fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def user_folder(path: Path) -> Path:
    """A folder holding a user's own file (what --force must never delete)."""
    path.mkdir()
    (path / "thesis.tex").write_text("precious")
    return path


def predict(world: World, capture: Path | str, out: Path, *extra: str) -> list[str]:
    return ["predict", str(capture), "--out", str(out), "--model", str(world.model),
            "--prior", "guided", *extra]  # fmt: skip


# ------------------------------------------------------------------------------ the corpus
Case = Callable[[World, Path], tuple[list[str], str]]
CASES: dict[str, Case] = {}


def case(name: str) -> Callable[[Case], Case]:
    def register(fn: Case) -> Case:
        assert name not in CASES
        CASES[name] = fn
        return fn

    return register


# --- unsafe writes (issue cases 0-3) ---
@case("predict-force-user-folder")
def _(w: World, t: Path):
    return predict(w, w.capture, user_folder(t / "d"), "--force"), "did not write"


@case("predict-force-fifo")
def _(w: World, t: Path):
    return predict(w, w.capture, make_fifo(t / "fifo"), "--force"), "FIFO"


@case("predict-force-symlink")
def _(w: World, t: Path):
    (t / "target").mkdir()
    (t / "link").symlink_to(t / "target")
    return predict(w, w.capture, t / "link", "--force"), "symbolic link"


@case("predict-out-under-file")
def _(w: World, t: Path):
    (t / "file").write_text("x")
    return predict(w, w.capture, t / "file" / "out"), "not a folder"


@case("predict-out-is-file-no-force")
def _(w: World, t: Path):
    (t / "out").write_text("x")
    return predict(w, w.capture, t / "out", "--force"), "not a folder"


@case("calibrate-force-fifo")
def _(w: World, t: Path):
    argv = ["calibrate", "--raytrix", str(XML), "--image-size", "512", "384", "--out",
            str(make_fifo(t / "fifo")), "--force"]  # fmt: skip
    return argv, "FIFO"


@case("calibrate-force-folder")
def _(w: World, t: Path):
    argv = ["calibrate", "--raytrix", str(XML), "--image-size", "512", "384", "--out",
            str(user_folder(t / "d")), "--force"]  # fmt: skip
    return argv, "is a folder"


@case("calibrate-out-under-file")
def _(w: World, t: Path):
    (t / "file").write_text("x")
    argv = ["calibrate", "--raytrix", str(XML), "--image-size", "512", "384", "--out",
            str(t / "file" / "c.json")]  # fmt: skip
    return argv, "not a folder"


@case("import-force-user-folder")
def _(w: World, t: Path):
    argv = [
        "import",
        "--raw",
        str(w.capture / "raw.png"),
        "--calibration",
        str(w.capture / "calibration.json"),
        "--out",
        str(user_folder(t / "d")),
        "--force",
    ]
    return argv, "did not write"  # fmt: skip


@case("simulate-out-fifo")
def _(w: World, t: Path):
    return ["simulate", str(make_fifo(t / "fifo")), "--size", "64", "64"], "FIFO"


@case("stacks-force-user-folder")
def _(w: World, t: Path):
    argv = ["stacks", "build", str(w.capture.parent), "--out", str(user_folder(t / "d")),
            "--force", "--no-progress"]  # fmt: skip
    return argv, "did not write"


@case("evaluate-force-user-folder")
def _(w: World, t: Path):
    argv = ["evaluate", str(w.capture), "--out", str(user_folder(t / "d")), "--force",
            "--model", str(w.model), "--prior", "guided"]  # fmt: skip
    return argv, "did not write"


@case("benchmark-force-user-folder")
def _(w: World, t: Path):
    argv = ["benchmark", "--preset", "mini", "--out", str(user_folder(t / "d")), "--force",
            "--work", str(t / "work")]  # fmt: skip
    return argv, "did not write"


@case("demo-force-user-folder")
def _(w: World, t: Path):
    return ["demo", "--out", str(user_folder(t / "d")), "--force"], "did not write"


@case("stereo-gt-fifo")
def _(w: World, t: Path):
    cap = copy_capture(w, t)
    make_fifo(cap / "depth_stereo.npy")
    return ["stereo-gt", str(cap), "--force"], "FIFO"


@case("stereo-gt-rgb-symlink")
def _(w: World, t: Path):
    cap = copy_capture(w, t)
    (t / "elsewhere.png").write_bytes(b"user's")
    (cap / "stereo_rgb.png").symlink_to(t / "elsewhere.png")
    return ["stereo-gt", str(cap)], "symbolic link"


@case("train-out-under-file")
def _(w: World, t: Path):
    (t / "file").write_text("x")
    return ["train", str(w.dataset), "--out", str(t / "file" / "run")], "not a folder"


@case("predict-concurrent-writer")
def _(w: World, t: Path):
    return predict(w, w.capture, t / "out"), "another plenodepth process"


@case("predict-out-is-the-input")
def _(w: World, t: Path):
    cap = copy_capture(w, t)
    return predict(w, cap, cap, "--force"), "would replace the input"


@case("import-out-holds-the-input")
def _(w: World, t: Path):
    cap = copy_capture(w, t)
    argv = ["import", "--raw", str(cap / "raw.png"), "--calibration",
            str(cap / "calibration.json"), "--out", str(cap), "--force"]  # fmt: skip
    return argv, "would replace the input"


@case("calibrate-out-is-the-xml")
def _(w: World, t: Path):
    x = t / "c.xml"
    shutil.copy(XML, x)
    argv = ["calibrate", "--raytrix", str(x), "--image-size", "512", "384", "--out", str(x),
            "--force"]  # fmt: skip
    return argv, "would replace the input"


@case("train-out-is-the-dataset")
def _(w: World, t: Path):
    ds = _dataset(w, t)
    return ["train", str(ds), "--out", str(ds), "--resume"], "would replace the input"


# --- options out of range (argparse types) ---
for _name, _argv, _needle in [
    ("simulate-seed-negative", ["simulate", "OUT", "--seed", "-1"], "--seed"),
    ("stacks-size-huge", ["stacks", "build", "CAPS", "--out", "OUT", "--size", "100001"],
     "--size"),
    ("train-epochs-0", ["train", "DATA", "--out", "OUT", "--epochs", "0"], "--epochs"),
    ("train-epochs-negative", ["train", "DATA", "--out", "OUT", "--epochs", "-1"], "--epochs"),
    ("train-batch-0", ["train", "DATA", "--out", "OUT", "--batch-size", "0"], "--batch-size"),
    ("train-lr-nan", ["train", "DATA", "--out", "OUT", "--lr", "nan"], "--lr"),
    ("train-rings-3", ["train", "DATA", "--out", "OUT", "--rings", "3"], "--rings"),
    ("train-device-quantum", ["train", "DATA", "--out", "OUT", "--device", "quantum"], "device"),
    ("predict-device-quantum", ["predict", "CAP", "--out", "OUT", "--device", "quantum"],
     "device"),
    ("predict-threshold-nan", ["predict", "CAP", "--out", "OUT", "--texture-threshold", "nan"],
     "--texture-threshold"),
    ("predict-bit-depth-99", ["predict", "RAW", "--out", "OUT", "--bit-depth", "99"],
     "--bit-depth"),
    ("demo-size-huge", ["demo", "--out", "OUT", "--size", "100000", "100000"], "--size"),
    ("demo-seed-negative", ["demo", "--out", "OUT", "--seed", "-5"], "--seed"),
    ("evaluate-seed-text", ["evaluate", "CAP", "--out", "OUT", "--seed", "x"], "--seed"),
    ("stereo-gt-block-even", ["stereo-gt", "CAP", "--block-size", "4"], "--block-size"),
    ("import-bit-depth-99", ["import", "--raw", "R", "--out", "OUT", "--bit-depth", "99"],
     "--bit-depth"),
]:  # fmt: skip

    def _options(w: World, t: Path, argv=_argv, needle=_needle):  # noqa: ANN001, ANN202
        repl = {"OUT": str(t / "out"), "CAPS": str(w.capture.parent), "DATA": str(w.dataset),
                "CAP": str(w.capture), "RAW": str(w.capture / "raw.png"),
                "R": str(w.capture / "raw.png")}  # fmt: skip
        return [repl.get(a, a) for a in argv], needle

    case(_name)(_options)


# --- broken images and arrays ---
def _broken_file(name: str, data: bytes, needle: str) -> Case:
    def build(w: World, t: Path):  # noqa: ANN202
        cap = copy_capture(w, t)
        (cap / name).write_bytes(data)
        return predict(w, cap, t / "out"), needle

    return build


for _name, _file, _data, _needle in [
    ("raw-0-bytes", "raw.png", b"", "empty"),
    ("natural-0-bytes", "natural.png", b"", "empty"),
    ("white-0-bytes", "white.png", b"", "empty"),
    ("raw-garbage", "raw.png", os.urandom(2000), "not a readable image"),
    ("raw-png-signature-garbage", "raw.png", b"\x89PNG\r\n\x1a\n" + os.urandom(300),
     "not a readable image"),
    ("depth-gt-0-bytes", "depth_gt.npy", b"", "empty"),
    ("depth-gt-text", "depth_gt.npy", b"hello world, not an array", "npy"),
    ("capture-json-0-bytes", "capture.json", b"", "empty"),
    ("calibration-0-bytes", "calibration.json", b"", "calibration.json"),
    ("scene-json-garbage", "scene.json", b"{not json", "not valid JSON"),
]:  # fmt: skip
    case(f"predict-{_name}")(_broken_file(_file, _data, _needle))


@case("predict-raw-truncated")
def _(w: World, t: Path):
    cap = copy_capture(w, t)
    data = (cap / "raw.png").read_bytes()
    (cap / "raw.png").write_bytes(data[: len(data) // 2])
    return predict(w, cap, t / "out"), "not a readable image"


@case("predict-depth-gt-pickle")
def _(w: World, t: Path):
    cap = copy_capture(w, t)
    np.save(cap / "depth_gt.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    return predict(w, cap, t / "out"), "pickled"


@case("predict-all-zero-raw")
def _(w: World, t: Path):
    from plenodepth.io import read_image, write_png

    cap = copy_capture(w, t)
    write_png(cap / "raw.png", np.zeros_like(read_image(cap / "raw.png")))
    return predict(w, cap, t / "out", "--texture-threshold", "0.5"), "sparse points"


@case("predict-bare-raw-beyond-bit-depth")
def _(w: World, t: Path):
    argv = predict(w, w.capture / "raw.png", t / "out", "--calibration",
                   str(w.capture / "calibration.json"), "--bit-depth", "8")  # fmt: skip
    return argv, "8-bit range"


# --- calibration.json ---
def _calib(change: Callable[[dict], object], needle: str) -> Case:
    def build(w: World, t: Path):  # noqa: ANN202
        cap = copy_capture(w, t)
        edit_json(cap / "calibration.json", change)
        return predict(w, cap, t / "out"), needle

    return build


def _set(path: str, value: object) -> Callable[[dict], None]:
    def change(d: dict) -> None:
        *head, last = path.split(".")
        for k in head:
            d = d[k]
        d[last] = value

    return change


for _name, _change, _needle in [
    ("grid-null", _set("grid", None), '"grid" is None'),
    ("grid-list", _set("grid", [1, 2]), '"grid" is [1, 2]'),
    ("rotation-nan", _set("grid.rotation_rad", float("nan")), "rotation_rad"),
    ("reference-nan", _set("grid.reference_px", [float("nan"), 1.0]), "reference_px"),
    ("pitch-1e9", _set("grid.pitch_px", 1e9), "pitch_px"),
    ("pitch-text", _set("grid.pitch_px", "big"), "pitch_px"),
    ("lens-border-1e6", _set("grid.lens_border_px", 1e6), "lens_border_px"),
    ("distortion-1e3", _set("grid.distortion", [1e3, 0.0]), "distortion"),
    ("image-size-huge", _set("grid.image_size", [10**9, 10**9]), "image_size"),
    ("type-map-bad", _set("grid.type_map", [0, 0, 0]), "type_map"),
]:
    case(f"calibration-{_name}")(_calib(_change, _needle))


@case("calibration-deep-json")
def _(w: World, t: Path):
    cap = copy_capture(w, t)
    (cap / "calibration.json").write_text(deep_json())
    return predict(w, cap, t / "out"), "nested too deeply"


@case("calibration-binary")
def _(w: World, t: Path):
    cap = copy_capture(w, t)
    (cap / "calibration.json").write_bytes(b"\x00\xff\xfe" * 50)
    return predict(w, cap, t / "out"), "calibration.json"


@case("calibration-version-text")
def _(w: World, t: Path):
    cap = copy_capture(w, t)
    edit_json(cap / "calibration.json", _set("version", "1"))
    return predict(w, cap, t / "out"), "integer"


@case("calibration-camera-text")
def _(w: World, t: Path):
    cap = copy_capture(w, t)
    edit_json(cap / "calibration.json", _set("camera.focal_length_mm", "long"))
    return predict(w, cap, t / "out"), "focal_length_mm"


@case("simulate-camera-bad-json")
def _(w: World, t: Path):
    (t / "cam.json").write_text("{bad")
    return ["simulate", str(t / "sim"), "--camera", str(t / "cam.json")], "cam.json"


@case("calibration-deep-json-names-the-file")
def _(w: World, t: Path):
    (t / "deep.json").write_text(deep_json())
    argv = predict(w, w.capture / "raw.png", t / "out", "--calibration", str(t / "deep.json"))
    return argv, "deep.json"


@case("import-camera-deep-json-names-the-file")
def _(w: World, t: Path):
    (t / "cam.json").write_text(deep_json())
    argv = ["import", "--raw", str(w.capture / "raw.png"), "--calibration",
            str(w.capture / "calibration.json"), "--camera", str(t / "cam.json"), "--out",
            str(t / "out")]  # fmt: skip
    return argv, "cam.json"


@case("stacks-info-deep-json-names-the-file")
def _(w: World, t: Path):
    ds = _dataset(w, t)
    (ds / "dataset.json").write_text(deep_json())
    return ["stacks", "info", str(ds)], "dataset.json"


# --- capture.json ---
for _name, _value, _needle in [
    ("bit-depth-text", "twelve", "bit_depth"),
    ("bit-depth-null", None, "bit_depth"),
    ("bit-depth-99", 99, "bit_depth"),
    ("version-text", "1", "integer 1"),
    ("version-99", 99, "version 99"),
    ("bayer-number", 5, "bayer_pattern"),
]:
    _key = {"bit": "bit_depth", "ver": "version", "bay": "bayer_pattern"}[_name[:3]]

    def _meta(w: World, t: Path, key=_key, value=_value, needle=_needle):  # noqa: ANN001, ANN202
        cap = copy_capture(w, t)
        edit_json(cap / "capture.json", _set(key, value))
        return predict(w, cap, t / "out"), needle

    case(f"capture-json-{_name}")(_meta)


@case("capture-json-list")
def _(w: World, t: Path):
    cap = copy_capture(w, t)
    (cap / "capture.json").write_text("[1, 2, 3]")
    return predict(w, cap, t / "out"), "JSON object"


@case("capture-json-deep")
def _(w: World, t: Path):
    cap = copy_capture(w, t)
    (cap / "capture.json").write_text(deep_json())
    return predict(w, cap, t / "out"), "nested too deeply"


# --- model files and cards ---
def _model(build_model: Callable[[Path], None], needle: str) -> Case:
    def build(w: World, t: Path):  # noqa: ANN202
        m = copy_model(w, t)
        build_model(m)
        argv = ["predict", str(w.capture), "--out", str(t / "out"), "--model", str(m),
                "--prior", "guided"]  # fmt: skip
        return argv, needle

    return build


def _torch_pickle(m: Path) -> None:
    import torch

    torch.save({"w": torch.zeros(3)}, m)


def _raw_pickle(m: Path) -> None:
    m.write_bytes(pickle.dumps({"w": [1, 2, 3]}))


def _truncate(m: Path) -> None:
    m.write_bytes(m.read_bytes()[:100])


def _huge_header(m: Path) -> None:
    m.write_bytes((2**60).to_bytes(8, "little") + b"{}")


def _wrong_shapes(m: Path) -> None:
    edit_json(m.with_suffix(".json"), _set("model.widths", [16, 16, 16, 16, 16]))


def _nan_weights(m: Path) -> None:
    from safetensors.torch import load_file, save_file

    state = load_file(str(m))
    key = next(k for k, v in state.items() if v.is_floating_point())
    state[key] = state[key] * float("nan")
    save_file(state, str(m))


for _name, _fn, _needle in [
    ("torch-pickle", _torch_pickle, "pickles are never loaded"),
    ("raw-pickle", _raw_pickle, "pickles are never loaded"),
    ("garbage", lambda m: m.write_bytes(os.urandom(512)), "not a safetensors file"),
    ("truncated", _truncate, "not a safetensors file"),
    ("header-too-large", _huge_header, "not a safetensors file"),
    ("empty", lambda m: m.write_bytes(b""), "not a safetensors file"),
    ("wrong-shapes", _wrong_shapes, "another shape"),
    ("nan-weights", _nan_weights, "NaN"),
    ("card-list", lambda m: m.with_suffix(".json").write_text("[1]"), "model card"),
    ("card-binary", lambda m: m.with_suffix(".json").write_bytes(b"\x00\xff" * 20), "binary"),
    ("card-threshold-text", lambda m: edit_json(m.with_suffix(".json"),
                                                _set("texture_threshold", "high")),
     "texture_threshold"),
    ("card-version-99", lambda m: edit_json(m.with_suffix(".json"), _set("version", 99)),
     "version 99"),
    ("card-version-text", lambda m: edit_json(m.with_suffix(".json"), _set("version", "1")),
     "integer 1"),
    ("card-model-null", lambda m: edit_json(m.with_suffix(".json"), _set("model", None)),
     '"model"'),
    ("card-deep", lambda m: m.with_suffix(".json").write_text(deep_json()), "nested too deeply"),
    ("card-target-bogus", lambda m: edit_json(m.with_suffix(".json"),
                                              _set("model.target", "sideways")), '"model"'),
    ("card-envelope-text", lambda m: edit_json(m.with_suffix(".json"), _set("envelope", "wide")),
     "envelope"),
    ("card-envelope-inverted", lambda m: edit_json(m.with_suffix(".json"),
                                                   _set("envelope", {"pitch_px": [40, 20]})),
     "0 < lo <= hi"),
    ("card-envelope-field", lambda m: edit_json(m.with_suffix(".json"),
                                                _set("envelope", {"pitch": [18, 42]})),
     "unknown field"),
    ("card-envelope-rtol", lambda m: edit_json(m.with_suffix(".json"),
                                               _set("envelope", {"rtol": -1})), "rtol"),
]:  # fmt: skip
    case(f"model-{_name}")(_model(_fn, _needle))


@case("evaluate-model-garbage")
def _(w: World, t: Path):
    m = copy_model(w, t)
    m.write_bytes(os.urandom(256))
    argv = ["evaluate", str(w.capture), "--out", str(t / "out"), "--model", str(m),
            "--methods", "network", "--prior", "guided"]  # fmt: skip
    return argv, "not a safetensors file"


# --- training ---
def _dataset(w: World, t: Path, change: Callable[[dict], object] | None = None) -> Path:
    dst = t / "stacks"
    shutil.copytree(w.dataset, dst)
    if change is not None:
        edit_json(dst / "dataset.json", change)
    return dst


@case("train-dataset-no-splits")
def _(w: World, t: Path):
    ds = _dataset(w, t, lambda d: d.pop("splits") and None)
    return ["train", str(ds), "--out", str(t / "run")], '"splits"'


@case("train-dataset-rings-text")
def _(w: World, t: Path):
    ds = _dataset(w, t, _set("rings", "x"))
    return ["train", str(ds), "--out", str(t / "run")], '"rings"'


@case("train-dataset-deep")
def _(w: World, t: Path):
    ds = _dataset(w, t)
    (ds / "dataset.json").write_text(deep_json())
    return ["train", str(ds), "--out", str(t / "run")], "nested too deeply"


@case("train-bad-init")
def _(w: World, t: Path):
    m = copy_model(w, t)
    m.write_bytes(b"\x80\x04garbage-pickle")
    return ["train", str(w.dataset), "--out", str(t / "run"), "--init", str(m)], "pickles"


@case("train-fails-after-start")
def _(w: World, t: Path):
    # The set has exact ground truth; asking for stereo fails inside the run, after the run
    # folder was made: nothing of it may stay behind.
    argv = ["train", str(w.dataset), "--out", str(t / "run"), "--gt", "stereo", "--epochs", "1"]
    return argv, "stereo"


@case("train-resume-empty-last-json")
def _(w: World, t: Path):
    run = t / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.safetensors").write_bytes(b"")
    (run / "checkpoints" / "last.json").write_text("")
    argv = ["train", str(w.dataset), "--out", str(run), "--resume", "--preset", "tiny"]
    return argv, "empty"


@case("train-resume-garbage-checkpoint")
def _(w: World, t: Path):
    run = t / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.safetensors").write_bytes(os.urandom(64))
    (run / "checkpoints" / "last.json").write_text(
        '{"trainer": {}, "optimizer": {"scalars": {}, "param_groups": []}}'
    )
    argv = ["train", str(w.dataset), "--out", str(run), "--resume", "--preset", "tiny"]
    return argv, "not a safetensors file"


@case("train-resume-nothing-to-resume")
def _(w: World, t: Path):
    return ["train", str(w.dataset), "--out", str(user_folder(t / "run")), "--resume"], (
        "no checkpoint"
    )


@case("train-user-folder")
def _(w: World, t: Path):
    return ["train", str(w.dataset), "--out", str(user_folder(t / "run"))], "not empty"


@case("simulate-force-user-scene-folder")
def _(w: World, t: Path):
    user_folder(t / "sim")
    user_folder(t / "sim" / "scene_0000")
    argv = ["simulate", str(t / "sim"), "--size", "48", "48", "--samples", "1", "--force"]
    return argv, "did not write"


# --- import ---
def _layout(text: str | bytes, suffix: str = ".toml") -> Case:
    def build(w: World, t: Path):  # noqa: ANN202
        lay = t / f"layout{suffix}"
        if isinstance(text, bytes):
            lay.write_bytes(text)
        else:
            lay.write_text(text)
        argv = ["import", "--layout", str(lay), "--root", str(w.capture.parent), "--out",
                str(t / "out")]  # fmt: skip
        return argv, str(lay.name)

    return build


_FILES = '[files]\nraw = "{id}/raw.png"\ncalibration = "{id}/calibration.json"\n'
for _name, _text in [
    ("binary", b"\x00\xff\xfe\x00" * 30),
    ("bit-depth-text", _FILES + '[options]\nbit_depth = "twelve"\n'),
    ("options-list", _FILES + "options = [1, 2]\n"),
    ("require-int", _FILES + "[options]\nrequire = 5\n"),
    ("not-toml", "this is [not toml"),
]:
    case(f"import-layout-{_name}")(_layout(_text))
case("import-layout-deep-json")(_layout(deep_json(), ".json"))


@case("import-raw-0-bytes")
def _(w: World, t: Path):
    (t / "raw.png").write_bytes(b"")
    argv = ["import", "--raw", str(t / "raw.png"), "--calibration",
            str(w.capture / "calibration.json"), "--out", str(t / "out")]  # fmt: skip
    return argv, "empty"


@case("import-xml-garbage")
def _(w: World, t: Path):
    (t / "c.xml").write_bytes(os.urandom(300))
    argv = ["import", "--raw", str(w.capture / "raw.png"), "--xml", str(t / "c.xml"), "--out",
            str(t / "out")]  # fmt: skip
    return argv, "c.xml"


# --- calibrate ---
@case("calibrate-white-0-bytes")
def _(w: World, t: Path):
    (t / "white.png").write_bytes(b"")
    return ["calibrate", str(t / "white.png"), "--out", str(t / "c.json")], "empty"


@case("calibrate-white-garbage")
def _(w: World, t: Path):
    (t / "white.png").write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(500))
    return ["calibrate", str(t / "white.png"), "--out", str(t / "c.json")], "not a readable"


@case("calibrate-raytrix-image-size-huge")
def _(w: World, t: Path):
    argv = ["calibrate", "--raytrix", str(XML), "--image-size", "1000000000", "1000000000",
            "--out", str(t / "c.json")]  # fmt: skip
    return argv, "1000000000"


def _xml(old: str, new: str, needle: str) -> Case:
    def build(w: World, t: Path):  # noqa: ANN202
        x = t / "c.xml"
        text = XML.read_text()
        assert old in text
        x.write_text(text.replace(old, new))
        argv = ["calibrate", "--raytrix", str(x), "--image-size", "512", "384", "--out",
                str(t / "c.json")]  # fmt: skip
        return argv, needle

    return build


_D = '<diameter units="pix">23.310000000000</diameter>'
_B = '<lens_border units="pix">1.000000000000</lens_border>'
for _name, _old, _new, _needle in [
    ("diameter-1e9", _D, '<diameter units="pix">1e9</diameter>', "diameter"),
    ("diameter-nan", _D, '<diameter units="pix">nan</diameter>', "diameter"),
    ("lens-border-1e9", _B, '<lens_border units="pix">1e9</lens_border>', "lens_border"),
    ("lens-border-minus-1e9", _B, '<lens_border units="pix">-1e9</lens_border>', "lens_border"),
]:
    case(f"calibrate-raytrix-{_name}")(_xml(_old, _new, _needle))


# --- stacks, stereo-gt, simulate ---
@case("stacks-no-captures")
def _(w: World, t: Path):
    (t / "empty").mkdir()
    return ["stacks", "build", str(t / "empty"), "--out", str(t / "out"), "--no-progress"], (
        "no capture folders"
    )


@case("stacks-capture-depth-gt-0-bytes")
def _(w: World, t: Path):
    caps = t / "caps"
    cap = copy_capture(w, caps, "scene_0")
    (cap / "depth_gt.npy").write_bytes(b"")
    return ["stacks", "build", str(caps), "--out", str(t / "out"), "--no-progress"], "empty"


@case("stereo-gt-no-pair")
def _(w: World, t: Path):
    cap = copy_capture(w, t)
    return ["stereo-gt", str(cap)], "stereo"


@case("simulate-out-under-file")
def _(w: World, t: Path):
    (t / "file").write_text("x")
    return ["simulate", str(t / "file" / "sim"), "--size", "64", "64"], "not a folder"


# ------------------------------------------------------------------------------ the test
#: Cases whose fix lies in files other work owns (listed in the issue's closing note).
KNOWN_GAPS: dict[str, str] = {}


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(n, marks=pytest.mark.xfail(reason=KNOWN_GAPS[n], strict=False))
        if n in KNOWN_GAPS
        else n
        for n in sorted(CASES)
    ],
)
def test_hostile_input(
    name: str, world: World, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    from plenodepth.io import output_lock

    case_dir = tmp_path / "case"
    case_dir.mkdir()
    argv, needle = CASES[name](world, case_dir)
    before, shared = snapshot(case_dir), snapshot(world.root)
    capfd.readouterr()
    lock = output_lock(case_dir / "out") if name == "predict-concurrent-writer" else None
    if lock is not None:  # another writer holds the output (in-process stand-in)
        from plenodepth import io

        lock.__enter__()
        held = dict(io._HELD)
        io._HELD.clear()  # so that this process's own attempt is not re-entrant
    try:
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse
            rc = exc.code
    finally:
        if lock is not None:
            io._HELD.update(held)
            lock.__exit__(None, None, None)
    out, err = capfd.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc not in (0, None), f"{name}: exit {rc}; stderr {err!r}"
    assert len(lines) == 1, f"{name}: {len(lines)} stderr lines:\n{err}"
    assert "Traceback" not in err and "unexpected" not in err, err
    assert needle in lines[0], f"{name}: {needle!r} not in {lines[0]!r}"
    assert snapshot(case_dir) == before, f"{name}: the case folder changed"
    assert snapshot(world.root) == shared, f"{name}: the shared inputs changed"
    for kept in case_dir.rglob("thesis.tex"):
        assert kept.read_text() == "precious"


def test_corpus_size() -> None:
    assert len(CASES) >= 100


@pytest.mark.parametrize("command", ["predict", "calibrate", "simulate", "import", "train"])
def test_read_only_output_folder(
    command: str,
    world: World,
    tmp_path: Path,
    capfd,
    monkeypatch,  # noqa: ANN001
) -> None:
    """A folder without write permission fails before any work, in one line."""
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    if hasattr(os, "geteuid") and os.geteuid() == 0:  # root writes anywhere: pretend
        import plenodepth.io

        real = os.access
        monkeypatch.setattr(plenodepth.io.os, "access",
                            lambda p, m: False if Path(p) == ro else real(p, m))  # fmt: skip
    out = ro / "out"
    argv = {
        "predict": predict(world, world.capture, out),
        "calibrate": ["calibrate", "--raytrix", str(XML), "--image-size", "512", "384",
                      "--out", str(out)],
        "simulate": ["simulate", str(out), "--size", "48", "48"],
        "import": ["import", "--raw", str(world.capture / "raw.png"), "--calibration",
                   str(world.capture / "calibration.json"), "--out", str(out)],
        "train": ["train", str(world.dataset), "--out", str(out)],
    }[command]  # fmt: skip
    try:
        capfd.readouterr()
        assert main(argv) == 2
        err = capfd.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "no write permission" in err, err
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


def test_force_keeps_user_files_in_plenodepth_output(world: World, tmp_path: Path) -> None:
    """--force on a folder plenodepth wrote replaces its files and carries the user's over."""
    out = tmp_path / "out"
    argv = predict(world, world.capture, out)
    assert main(argv) == 0
    (out / "notes.txt").write_text("mine")
    old = (out / "depth.npy").stat().st_mtime_ns
    assert main([*argv, "--force"]) == 0
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "depth.npy").stat().st_mtime_ns != old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging leftovers
    mode = stat.S_IMODE(out.stat().st_mode)
    assert mode & 0o444 == stat.S_IMODE((out / "depth.npy").stat().st_mode) & 0o444


# ------------------------------------------------------------------------------ properties
hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

SETTINGS = settings(
    max_examples=60, deadline=None, database=None, derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)  # fmt: skip

#: Values that confuse readers: wrong types, non-finite and out-of-range numbers.
SPECIAL = [None, True, "x", "1", "", [], {}, [1, 2], {"a": 1}, 0, -1, 1, 2**63, 10**30, 0.5,
           -0.0, 1e-300, 1e308, float("nan"), float("inf"), float("-inf")]  # fmt: skip
json_values = st.one_of(
    st.sampled_from(SPECIAL),
    st.recursive(
        st.none() | st.booleans() | st.integers(-(2**70), 2**70)
        | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
        lambda inner: st.lists(inner, max_size=3)
        | st.dictionaries(st.text(max_size=6), inner, max_size=3),
        max_leaves=6,
    ),
)  # fmt: skip


def _paths(doc: object, prefix: tuple = ()) -> list[tuple]:
    """Every node of a JSON document as a key path."""
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, (*prefix, i))
    return out


def mutate(data: st.DataObject, doc: object, only: tuple = (), skip: tuple | None = None) -> object:
    """One or two random edits: replace a node by any JSON value, or delete it.

    ``only``: edit inside this key path; ``skip``: never inside this one.
    """
    import copy

    doc = copy.deepcopy(doc)
    for _ in range(data.draw(st.integers(1, 2))):
        paths = [
            p for p in _paths(doc)[1:]
            if p[: len(only)] == only and (skip is None or p[: len(skip)] != skip)
        ] or [only]  # fmt: skip
        path = data.draw(st.sampled_from(paths))
        if not path:
            doc = data.draw(json_values)
            continue
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        if not isinstance(parent, dict | list):
            continue
        if data.draw(st.booleans()) and isinstance(parent, dict):
            parent[path[-1]] = data.draw(json_values)
        elif isinstance(parent, dict):
            parent.pop(path[-1], None)
        elif path[-1] < len(parent):
            if data.draw(st.booleans()):
                parent[path[-1]] = data.draw(json_values)
            else:
                parent.pop(path[-1])
    return doc


def _only_our_errors(fn: Callable[[], object]) -> None:
    try:
        fn()
    except PlenodepthError as exc:
        assert "\n" not in str(exc)


@pytest.mark.parametrize("block", ["grid", "camera"])
@SETTINGS
@given(data=st.data())
def test_calibration_json_mutations(
    world: World, tmp_path: Path, data: st.DataObject, block: str
) -> None:
    from plenodepth.calibration import load_calibration

    valid = json.loads((world.capture / "calibration.json").read_text())
    path = tmp_path / "calibration.json"
    # The camera block is mutated on its own, so that it gets its share of the examples.
    scope = {"only": ("camera",)} if block == "camera" else {"skip": ("camera",)}
    path.write_text(json.dumps(mutate(data, valid, **scope)))
    _only_our_errors(lambda: load_calibration(path))


@SETTINGS
@given(data=st.data())
def test_capture_json_mutations(world: World, tmp_path: Path, data: st.DataObject) -> None:
    from plenodepth.capture import load_capture

    cap = tmp_path / "cap"
    if not cap.exists():
        shutil.copytree(world.capture, cap)
    valid = json.loads((world.capture / "capture.json").read_text())
    (cap / "capture.json").write_text(json.dumps(mutate(data, valid)))
    _only_our_errors(lambda: load_capture(cap))


@SETTINGS
@given(data=st.data())
def test_model_card_mutations(world: World, tmp_path: Path, data: st.DataObject) -> None:
    from plenodepth.sparse.checkpoint import load_model

    m = tmp_path / "model.safetensors"
    if not m.exists():
        shutil.copy(world.model, m)
    valid = json.loads(world.model.with_suffix(".json").read_text())
    m.with_suffix(".json").write_text(json.dumps(mutate(data, valid)))
    _only_our_errors(lambda: load_model(m))


_XML_TEXT = XML.read_text() if XML.is_file() else ""
_NUMBERS = st.sampled_from(["nan", "inf", "-inf", "1e9", "-1e9", "0", "-0", "1e-300", "x", "",
                            "1e400", "23.31", "0x10", "  5  ", "1,5", "-3"])  # fmt: skip


@SETTINGS
@given(data=st.data())
def test_raytrix_xml_mutations(tmp_path: Path, data: st.DataObject) -> None:
    import re

    from plenodepth.calibration import read_raytrix_calibration

    text = _XML_TEXT
    values = list(re.finditer(r">([^<>]*)<", text))
    for _ in range(data.draw(st.integers(1, 4))):
        kind = data.draw(st.sampled_from(["value", "value", "cut", "drop-element", "bytes"]))
        if kind == "value" and values:
            m = data.draw(st.sampled_from(values))
            new = data.draw(_NUMBERS | st.text(max_size=6))
            text = text[: m.start(1)] + new + text[m.end(1) :]
            values = list(re.finditer(r">([^<>]*)<", text))
        elif kind == "cut":
            text = text[: data.draw(st.integers(0, len(text)))]
        elif kind == "drop-element":
            tags = re.findall(r"<([a-z_]+)[ >]", text)
            if tags:
                tag = data.draw(st.sampled_from(tags))
                text = re.sub(rf"<{tag}[ >].*?</{tag}>", "", text, count=1, flags=re.S)
        else:
            pos = data.draw(st.integers(0, len(text)))
            text = text[:pos] + data.draw(st.text(max_size=5)) + text[pos:]
    path = tmp_path / "c.xml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    _only_our_errors(lambda: read_raytrix_calibration(path, (512, 384)))


def test_force_replaces_a_legacy_output_keeping_user_files(world: World, tmp_path: Path) -> None:
    """Outputs of plenodepth 0.1.0 (no manifest) are recognised by their own files."""
    from plenodepth.io import MANIFEST, legacy_listing

    out = tmp_path / "out"
    argv = predict(world, world.capture, out)
    assert main(argv) == 0
    (out / MANIFEST).unlink()  # as 0.1.0 wrote it: no manifest, no uncertainty map
    for name in ("depth_uncertainty.npy", "depth_uncertainty_preview.png"):
        (out / name).unlink()
    (out / "thesis.tex").write_text("precious")
    assert "thesis.tex" not in (legacy_listing(out) or [])
    assert main([*argv, "--force"]) == 0
    assert (out / "thesis.tex").read_text() == "precious" and (out / MANIFEST).is_file()
    # The same for an evaluation report (docs/results/... were written by 0.1.0).
    report = tmp_path / "report"
    (report / "figures").mkdir(parents=True)
    (report / "results.json").write_text("{}")
    (report / "tables.md").write_text("# tables")
    (report / "figures" / "qualitative.png").write_bytes(b"png")
    (report / "figures" / "mine.png").write_bytes(b"mine")
    assert sorted(legacy_listing(report)) == ["figures/qualitative.png", "results.json",
                                              "tables.md"]  # fmt: skip


@SETTINGS
@given(data=st.data())
def test_import_layout_mutations(tmp_path: Path, data: st.DataObject) -> None:
    from plenodepth.ingest import DatasetLayout

    valid = {"files": {"raw": "{id}/raw.png", "calibration": "{id}/calibration.json"},
             "options": {"bit_depth": 12, "bayer": "RGGB", "require": ["raw"], "id": "[^/]+",
                         "name": "cap_{id}", "depth_scale": 0.001}}  # fmt: skip
    path = tmp_path / "layout.json"
    path.write_text(json.dumps(mutate(data, valid)))
    _only_our_errors(lambda: DatasetLayout.from_file(path))


@SETTINGS
@given(data=st.data())
def test_dataset_json_mutations(world: World, tmp_path: Path, data: st.DataObject) -> None:
    from plenodepth.commands.train import check_dataset_info

    ds = tmp_path / "stacks"
    ds.mkdir(exist_ok=True)
    valid = json.loads((world.dataset / "dataset.json").read_text())
    (ds / "dataset.json").write_text(json.dumps(mutate(data, valid)))
    _only_our_errors(lambda: check_dataset_info(str(ds)))
