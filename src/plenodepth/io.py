"""Small, safe file helpers: atomic writes, 16-bit PNG I/O, output-folder guards."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from .errors import PlenodepthError

_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: a reader sees the old file or the new, never half."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp creates 0600 files; results should get the user's usual permissions.
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for reports: numpy scalars and arrays as numbers, else str."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def encode_png(image: NDArray[Any]) -> bytes:
    """PNG bytes of a uint8/uint16 grey ``(H, W)`` or RGB ``(H, W, 3)`` image (RGB order)."""
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"PNG needs uint8 or uint16, got {image.dtype}")
    arr = image
    if arr.ndim == 3:
        arr = np.ascontiguousarray(arr[..., ::-1])  # OpenCV stores BGR
    ok, buf = cv2.imencode(".png", arr)
    if not ok:
        raise PlenodepthError("could not encode PNG")
    return buf.tobytes()


def write_png(path: str | os.PathLike[str], image: NDArray[Any]) -> None:
    """Atomically write a uint8/uint16 grey or RGB PNG (lossless, 16-bit kept)."""
    atomic_write_bytes(path, encode_png(image))


def read_image(path: str | os.PathLike[str]) -> NDArray[Any]:
    """Read a PNG/TIFF/JPEG as stored (8 or 16 bit, grey or RGB order), or raise naming the file."""
    path = Path(path)
    if not path.is_file():
        raise PlenodepthError(f"{path}: file not found")
    data = np.fromfile(path, dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise PlenodepthError(f"{path}: not a readable image (expected PNG or TIFF)")
    if image.ndim == 3:
        if image.shape[2] == 4:
            image = image[..., :3]
        image = np.ascontiguousarray(image[..., ::-1])
    return image


def save_npy_bytes(array: NDArray[Any]) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def atomic_save_npy(path: str | os.PathLike[str], array: NDArray[Any]) -> None:
    atomic_write_bytes(path, save_npy_bytes(array))


def load_npy(path: str | os.PathLike[str]) -> NDArray[Any]:
    """Load a ``.npy`` array without ever unpickling (user files are untrusted)."""
    path = Path(path)
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise PlenodepthError(f"{path}: file not found") from None
    except ValueError as exc:
        raise PlenodepthError(f"{path}: not a plain numeric .npy array ({exc})") from None


def refuse_overwrite(out: str | os.PathLike[str], force: bool = False, hint: str = "") -> None:
    """Raise unless ``out`` is free or ``force`` is set (checked before any long work)."""
    if Path(out).exists() and not force:
        raise PlenodepthError(f"{out} already exists; pass --force to overwrite it{hint}")


@contextlib.contextmanager
def staged_output_dir(out: str | os.PathLike[str], force: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``out``; on success it replaces ``out`` in one rename.

    A failed run leaves no partial output, and an existing ``out`` is kept unless ``force``.
    """
    out = Path(out)
    refuse_overwrite(out, force)
    if out.exists() and not out.is_dir():
        raise PlenodepthError(f"{out} exists and is not a folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    backup = None
    if out.exists():
        backup = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, backup)
    os.replace(tmp, out)
    if backup is not None:
        shutil.rmtree(backup, ignore_errors=True)


def safe_child(root: str | os.PathLike[str], name: str) -> Path:
    """``root / name``, refusing names that would escape ``root`` (``..``, absolute paths)."""
    root_p = Path(root).resolve()
    child = (root_p / name).resolve()
    if child != root_p and root_p not in child.parents:
        raise PlenodepthError(f"refusing to write {name!r} outside the output folder {root_p}")
    return child
