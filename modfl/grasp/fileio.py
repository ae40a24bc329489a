"""Byte-deterministic writers and strict readers for the files of a GraspNet-1B root.

Determinism matters because the synthetic benchmark promises "same seed -> identical files": numpy's
`savez` stamps the wall-clock time into every zip member and scipy's `savemat` into the MAT header, so
both are wrapped here. Every file is written with `modfl.core.atomic.atomic_write_bytes` (atomic and durable, the
rule of every modfl writer). Readers turn every malformed file into a one-line `DataError` naming the file.
"""

from __future__ import annotations

import io
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np

from modfl.core.atomic import atomic_write_bytes
from modfl.errors import DataError

_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
_MAT_HEADER = b"MATLAB 5.0 MAT-file, written by modfl (deterministic header)"


def npz_bytes(arrays: dict[str, np.ndarray], compress: bool = True) -> bytes:
    buf = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, "w", compression=method) as zf:
        for key, val in arrays.items():
            arr = np.asarray(val)
            if arr.dtype == object:
                raise TypeError(f"npz member {key!r} is an object array; pickle is not allowed")
            member = io.BytesIO()
            np.lib.format.write_array(member, arr, allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_EPOCH)
            info.compress_type = method
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def save_npz(path: Path, arrays: dict[str, np.ndarray], compress: bool = True) -> None:
    atomic_write_bytes(path, npz_bytes(arrays, compress))


def save_npy(path: Path, arr: np.ndarray) -> None:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def png_bytes(img: np.ndarray) -> bytes:
    from PIL import Image

    img = np.ascontiguousarray(img)
    if img.dtype == np.uint16 and img.ndim == 2:
        pil = Image.fromarray(img, mode="I;16") if _pil_needs_mode() else Image.fromarray(img)
    elif img.dtype == np.uint8 and img.ndim in (2, 3):
        pil = Image.fromarray(img)
    else:
        raise TypeError(f"cannot write a PNG from a {img.dtype} array of shape {img.shape}")
    buf = io.BytesIO()
    pil.save(buf, format="PNG", compress_level=3)
    return buf.getvalue()


def _pil_needs_mode() -> bool:
    import PIL

    return int(PIL.__version__.split(".")[0]) < 11


def save_png(path: Path, img: np.ndarray) -> None:
    atomic_write_bytes(path, png_bytes(img))


def mat_bytes(fields: dict[str, np.ndarray]) -> bytes:
    import scipy.io

    buf = io.BytesIO()
    scipy.io.savemat(buf, fields, do_compression=False, oned_as="row")
    data = bytearray(buf.getvalue())
    # The first 116 bytes are free text that scipy fills with a timestamp; pin them.
    data[:116] = _MAT_HEADER.ljust(116, b" ")
    return bytes(data)


def save_mat(path: Path, fields: dict[str, np.ndarray]) -> None:
    atomic_write_bytes(path, mat_bytes(fields))


def annotation_xml(objects: list[dict]) -> bytes:
    """GraspNet's per-frame `annotations/%04d.xml`: one <obj> per object, pose in this frame's camera."""
    root = ET.Element("scene")
    for o in objects:
        el = ET.SubElement(root, "obj")
        ET.SubElement(el, "obj_id").text = str(int(o["obj_id"]))
        ET.SubElement(el, "obj_name").text = o.get("obj_name", f"{int(o['obj_id']):03d}.ply")
        ET.SubElement(el, "obj_path").text = o.get("obj_path", f"models/{int(o['obj_id']):03d}/nontextured.ply")
        ET.SubElement(el, "pos_in_world").text = " ".join(f"{v:.9f}" for v in o["pos"])
        ET.SubElement(el, "ori_in_world").text = " ".join(f"{v:.9f}" for v in o["quat_wxyz"])
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"


# ---------------------------------------------------------------- readers


def _fail(path: Path, what: str, fix: str = "regenerate the root or restore the file") -> DataError:
    return DataError(f"{path}: {what}; {fix}")


def load_png(path: Path, dtype: np.dtype | None = None, shape: tuple[int, ...] | None = None) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise _fail(path, "file is missing")
    try:
        with Image.open(path) as im:
            arr = np.array(im)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise _fail(path, f"not a readable PNG ({type(exc).__name__}: {exc})") from None
    if dtype is not None and arr.dtype != np.dtype(dtype):
        # PIL reports 16-bit greyscale as int32 in some modes; accept it when the values fit.
        if np.dtype(dtype) == np.uint16 and arr.dtype.kind in "iu" and arr.min(initial=0) >= 0 and arr.max(initial=0) < 65536:
            arr = arr.astype(np.uint16)
        else:
            raise _fail(path, f"PNG holds {arr.dtype}, expected {np.dtype(dtype)}")
    if shape is not None and arr.shape != tuple(shape):
        raise _fail(path, f"image is {arr.shape}, expected {tuple(shape)}")
    return arr


def load_npy(path: Path, shape: tuple | None = None) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise _fail(path, "file is missing")
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise _fail(path, f"not a readable .npy ({exc})") from None
    if shape is not None and not _shape_ok(arr.shape, shape):
        raise _fail(path, f"array has shape {arr.shape}, expected {_shape_str(shape)}")
    return arr


def load_npz(path: Path, required: dict[str, tuple | None] | None = None) -> dict[str, np.ndarray]:
    """Load every member eagerly (so truncation is detected here), checking required members' shapes.

    `required` maps member name to a shape pattern where None entries match any size.
    """
    path = Path(path)
    if not path.is_file():
        raise _fail(path, "file is missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise _fail(path, f"not a readable .npz (truncated or corrupt: {exc})") from None
    for key, shape in (required or {}).items():
        if key not in out:
            raise _fail(path, f"member {key!r} is missing (has {sorted(out)})")
        if shape is not None and not _shape_ok(out[key].shape, shape):
            raise _fail(path, f"member {key!r} has shape {out[key].shape}, expected {_shape_str(shape)}")
    return out


def load_mat(path: Path) -> dict[str, np.ndarray]:
    import scipy.io

    path = Path(path)
    if not path.is_file():
        raise _fail(path, "file is missing")
    try:
        return scipy.io.loadmat(path)
    except Exception as exc:  # scipy raises a zoo of types for corrupt MAT files
        raise _fail(path, f"not a readable MAT file ({type(exc).__name__}: {exc})") from None


def _shape_ok(actual: tuple, pattern: tuple) -> bool:
    return len(actual) == len(pattern) and all(p is None or a == p for a, p in zip(actual, pattern))


def _shape_str(pattern: tuple) -> str:
    return "(" + ",".join("N" if p is None else str(p) for p in pattern) + ")"
