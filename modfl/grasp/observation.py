"""What a robot observes, turned into the camera-frame cloud a GPD model predicts on, with one-line errors.

An :class:`Observation` is the frame's whole observed cloud (M, 3) float32 in the camera's optical frame (OpenCV:
x right, y down, z forward, metres). From a depth image it is built exactly as the GraspNet reader builds a frame
(``modfl.grasp.pointcloud.frame_cloud``: back-projection, then depth > 0 and the workspace mask, in pixel order),
so the same frame gives the same points whichever way it arrives. The network later samples its fixed number of
points from it; the collision filter uses all of it.

File readers for the CLI and for scripts: :func:`read_cloud` (.ply / .pcd via open3d, .npy), :func:`read_depth`
(16-bit PNG via pillow, .npy), :func:`read_mask` (PNG / .npy, nonzero = keep) and :func:`parse_intrinsics`
(a 3×3 .npy or ``fx,fy,cx,cy``); :func:`depth_from_ros_image` for ``sensor_msgs/Image`` depth messages.

Well-formed input that would silently put the cloud in the wrong place is refused with its likely cause
(:class:`ImplausibleInputError`): depth whose median valid value, after scaling, lies outside
``DEPTH_MEDIAN_RANGE_M`` (metres read with scale 1000, millimetres with scale 1), integer depth with scale 1,
intrinsics whose last row is not ``0 0 1`` (a transposed K) or whose principal point lies outside the image.
A depth frame without valid depth is an empty observation (zero grasps and a reason), not an error.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from modfl.core.checks import describe_path
from modfl.errors import UserError
from modfl.grasp.pointcloud import frame_cloud

CLOUD_SUFFIXES = (".ply", ".pcd", ".npy")
DEPTH_SUFFIXES = (".png", ".npy")
MASK_SUFFIXES = (".png", ".npy")


# The median of a frame's valid depth, after scaling, must lie here for the frame to be believed: a tabletop or
# bin-picking camera sees its scene from a few centimetres to a few metres. Outside it the units are almost surely
# wrong (metres read as millimetres put the cloud 0.7 mm away, millimetres read as metres 700 m away).
DEPTH_MEDIAN_RANGE_M = (0.05, 10.0)
_RANGE_SAMPLE = 20000  # valid pixels the median is taken over (an even stride of them), bounding its cost


class ImplausibleInputError(UserError):
    """Well-formed input that cannot be what the caller meant (depth units, scale or intrinsics that put the cloud
    in the wrong place); the message names the likely cause. The CLI prints the same text and exits 2."""


@dataclass
class Observation:
    """One frame's observed cloud. ``prep_s`` is the time spent building it (counted as pre-processing).

    A depth frame with no valid pixel (inside the mask) is an *empty* observation: ``points`` is (0, 3) and
    ``reason`` says why; predicting on it gives zero grasps with that reason instead of an error."""

    points: np.ndarray
    source: str = "cloud"
    intrinsics: np.ndarray | None = None  # the 3×3 K when the frame came from a depth image (used for pictures)
    prep_s: float = field(default=0.0, repr=False)
    reason: str = ""

    @property
    def empty(self) -> bool:
        return len(self.points) == 0

    @classmethod
    def from_cloud(cls, points, source: str = "cloud") -> "Observation":
        """A camera-frame (N, 3) cloud in metres; every point must be finite (drop NaN rows before calling)."""
        t0 = time.perf_counter()
        pts = check_cloud(points, source)
        return cls(pts, source, None, time.perf_counter() - t0)

    @classmethod
    def from_depth(cls, depth, intrinsics, mask=None, depth_scale: float = 1000.0, source: str = "depth",
                   depth_range_m: tuple[float, float] | None = DEPTH_MEDIAN_RANGE_M) -> "Observation":
        """A depth image (H, W): uint16 in units of 1/depth_scale m (GraspNet and RealSense: mm, scale 1000) or float
        (ROS 32FC1: metres, scale 1). Pixels ≤ 0 or non-finite have no depth. ``mask`` (H, W), nonzero = inside the
        workspace, restricts the cloud as the reader's workspace mask does. Implausible units or intrinsics raise
        :class:`ImplausibleInputError`: the median valid depth after scaling must lie in ``depth_range_m``
        (``None`` skips that check), integer depth needs a scale > 1, K's last row must be ``0 0 1``. A frame
        without valid depth is an empty observation (zero grasps), not an error."""
        t0 = time.perf_counter()
        d = check_depth(depth, source)
        K = as_intrinsics(intrinsics, source)
        check_principal_point(K, d.shape, source)
        scale = check_depth_scale(d, depth_scale, source)
        cloud, keep = frame_cloud(d, None, K, scale, None)
        if d.dtype.kind == "f":
            keep &= np.isfinite(d)
        if mask is not None:
            m = np.asarray(mask)
            if m.shape != d.shape:
                raise UserError(f"{source}: workspace mask has shape {m.shape} but the depth image {d.shape}; "
                                "they must match pixel for pixel")
            keep &= m != 0
        if not keep.any():
            where = " inside the workspace mask" if mask is not None and (d > 0).any() else ""
            reason = f"no pixel has depth > 0{where}"
            return cls(np.zeros((0, 3), np.float32), source, K, time.perf_counter() - t0, reason)
        if depth_range_m is not None:
            check_depth_range(d[keep], scale, d.dtype, depth_range_m, source)
        return cls(cloud[keep].astype(np.float32, copy=False), source, K, time.perf_counter() - t0)


# ---------------------------------------------------------------- validation


def check_cloud(points, source: str = "cloud") -> np.ndarray:
    try:
        arr = np.asarray(points)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{source}: not an array of points ({exc})") from None
    if arr.dtype.kind not in "fiu":
        raise UserError(f"{source}: points have dtype {arr.dtype}; pass an (N, 3) float array in metres")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise UserError(f"{source}: points have shape {arr.shape}; pass an (N, 3) array (x, y, z per row, camera frame, m)")
    if arr.shape[0] == 0:
        raise UserError(f"{source}: the cloud is empty (0 points); nothing to grasp")
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise UserError(f"{source}: {len(bad)} of {len(arr)} points are NaN or infinite (first at row {bad[0]}); "
                        "drop them first, e.g. points[np.isfinite(points).all(axis=1)]")
    return arr.astype(np.float32, copy=False)


def check_depth(depth, source: str = "depth") -> np.ndarray:
    d = np.asarray(depth)
    if d.dtype != np.uint16 and d.dtype.kind != "f":
        raise UserError(f"{source}: depth has dtype {d.dtype}; pass uint16 (raw units, e.g. mm with depth scale 1000) "
                        "or float (e.g. metres with depth scale 1)")
    if d.ndim != 2 or min(d.shape) < 2:
        raise UserError(f"{source}: depth has shape {d.shape}; pass one single-channel (H, W) image")
    return d


def check_depth_scale(d: np.ndarray, depth_scale, source: str) -> float:
    """A positive finite scale; integer depth with scale ≤ 1 (whole metres) is refused as the likely mm mix-up."""
    try:
        scale = float(depth_scale)
    except (TypeError, ValueError):
        raise UserError(f"{source}: depth scale {depth_scale!r} is not a number "
                        "(raw units per metre: 1000 for mm)") from None
    if not np.isfinite(scale) or scale <= 0:
        raise UserError(f"{source}: depth scale is {depth_scale}; it must be > 0 (raw units per metre: 1000 for mm)")
    if d.dtype.kind in "iu" and scale <= 1:
        raise ImplausibleInputError(
            f"{source}: integer ({d.dtype}) depth with --depth-scale {scale:g} would be whole metres; 16-bit depth "
            "is millimetres: use --depth-scale 1000 (depth_scale=1000), or float metres with scale 1")
    return scale


def check_depth_range(valid: np.ndarray, scale: float, dtype: np.dtype, bounds: tuple[float, float],
                      source: str) -> None:
    """The median of the valid raw depth values, divided by ``scale``, must lie within ``bounds`` (metres)."""
    lo, hi = bounds
    step = max(1, len(valid) // _RANGE_SAMPLE)
    raw = float(np.median(valid[::step]))
    median = raw / scale
    if lo <= median <= hi:
        return
    if median < lo and dtype.kind == "f" and scale >= 100 and lo <= raw <= hi:
        cause, fix = f"depth looks like metres but --depth-scale is {scale:g}", "use 1 for metres (ROS 32FC1)"
    elif median > hi and scale < 100 and lo <= raw / 1000 <= hi:
        cause, fix = f"depth looks like millimetres with --depth-scale {scale:g}", "use 1000 for millimetres"
    else:
        cause = f"depth implausible for a tabletop camera with --depth-scale {scale:g}"
        fix = "check the depth's units and the scale (raw units per metre: 1000 for mm, 1 for m)"
    raise ImplausibleInputError(f"{source}: {cause}: the median valid depth is {median:.3g} m, outside "
                                f"{lo:g}–{hi:g} m; {fix}")


_K_NAMES = {(0, 0): "fx", (1, 1): "fy", (0, 2): "cx", (1, 2): "cy"}


def as_intrinsics(intrinsics, source: str = "intrinsics") -> np.ndarray:
    """A 3×3 camera matrix from a 3×3 array or the four numbers (fx, fy, cx, cy), checked by
    :func:`check_intrinsics`."""
    try:
        K = np.asarray(intrinsics, dtype=np.float64)
    except (TypeError, ValueError):
        raise UserError(f"{source}: intrinsics are not numbers; pass a 3x3 matrix K or fx,fy,cx,cy") from None
    if K.shape == (4,):
        for name, v in zip(("fx", "fy", "cx", "cy"), K):
            if not np.isfinite(v):
                raise UserError(f"{source}: intrinsics' {name} is {v}; fx, fy, cx, cy must be finite numbers")
        fx, fy, cx, cy = K
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif K.shape != (3, 3):
        raise UserError(f"{source}: intrinsics have shape {K.shape}; pass a 3x3 matrix K or the four numbers fx,fy,cx,cy")
    check_intrinsics(K, source)
    return K


def check_intrinsics(K: np.ndarray, source: str) -> None:
    """Finite entries (the first bad one named), last row ``0 0 1`` (a transposed K is called so), K[1, 0] = 0,
    fx > 0 and fy > 0."""
    bad = np.argwhere(~np.isfinite(K))
    if len(bad):
        r, c = map(int, bad[0])
        name = f"K[{r}][{c}]" + (f" ({_K_NAMES[r, c]})" if (r, c) in _K_NAMES else "")
        raise UserError(f"{source}: intrinsics' {name} is {K[r, c]}; every entry of K must be a finite number")
    if not np.allclose(K[2], (0.0, 0.0, 1.0)):
        row = ", ".join(f"{v:g}" for v in K[2])
        if np.allclose(K[:, 2], (0.0, 0.0, 1.0)) and K[2, :2].any():
            raise ImplausibleInputError(
                f"{source}: intrinsics' last row is ({row}), not (0, 0, 1): transposed? K is "
                "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (ROS CameraInfo.k is row-major); pass K.T")
        raise ImplausibleInputError(f"{source}: intrinsics' last row is ({row}); a camera matrix's last row is "
                                    "(0, 0, 1)")
    if K[1, 0] != 0:
        raise ImplausibleInputError(f"{source}: intrinsics' K[1][0] is {K[1, 0]:g}; a camera matrix is "
                                    "[[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    for (r, c), name in (((0, 0), "fx"), ((1, 1), "fy")):
        if K[r, c] <= 0:
            raise UserError(f"{source}: intrinsics' {name} is {K[r, c]:g}; the focal lengths fx and fy must be > 0 "
                            "(pixels)")


def check_principal_point(K: np.ndarray, shape: tuple[int, int], source: str) -> None:
    # a depth image at another resolution than its intrinsics (a downscaled stream with full-size K) puts the
    # principal point outside the image; the cloud would be silently distorted
    h, w = shape
    cx, cy = K[0, 2], K[1, 2]
    if not (0 <= cx <= w and 0 <= cy <= h):
        raise ImplausibleInputError(
            f"{source}: depth image is {w}x{h} but the intrinsics' principal point is ({cx:g}, {cy:g}); "
            "the depth must have the resolution the intrinsics were calibrated for")


# ---------------------------------------------------------------- ROS images

# sensor_msgs/Image depth encodings (REP 118): 16-bit unsigned millimetres or 32-bit float metres
ROS_DEPTH_ENCODINGS = {"16UC1": (np.uint16, 1000.0), "32FC1": (np.float32, 1.0)}


def depth_from_ros_image(msg) -> tuple[np.ndarray, float]:
    """(depth (H, W), depth_scale) from a ``sensor_msgs/Image`` (or anything with its fields: ``data``, ``height``,
    ``width``, ``step``, ``encoding``, ``is_bigendian``). Rows are ``step`` bytes apart (drivers may pad them); the
    byte order follows ``is_bigendian``. ``16UC1`` is millimetres (scale 1000), ``32FC1`` metres (scale 1); any
    other encoding is refused, since reading it as depth would put the cloud in the wrong place."""
    encoding = str(msg.encoding)
    if encoding not in ROS_DEPTH_ENCODINGS:
        raise UserError(f"depth image encoding {encoding!r}: pass a depth image, 16UC1 (millimetres) or 32FC1 "
                        "(metres), e.g. the camera's depth/image_rect_raw topic")
    dtype, scale = ROS_DEPTH_ENCODINGS[encoding]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * np.dtype(dtype).itemsize
    if h < 1 or w < 1 or step < row:
        raise UserError(f"depth image {w}x{h} {encoding} has step {step} bytes; a row needs at least {row}")
    try:  # bytes, or rclpy's array.array('B'): no copy
        buf = np.frombuffer(msg.data, np.uint8)
    except TypeError:  # a list of ints
        buf = np.asarray(msg.data, np.uint8)
    if buf.size < step * (h - 1) + row:
        raise UserError(f"depth image {w}x{h} {encoding} (step {step}) needs {step * (h - 1) + row} bytes of data, "
                        f"got {buf.size}")
    rows = np.lib.stride_tricks.as_strided(buf, (h, row), (step, 1))  # the padding after each row is skipped
    order = ">" if msg.is_bigendian else "<"
    depth = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(order)).reshape(h, w)
    return depth.astype(dtype, copy=False), scale


# ---------------------------------------------------------------- files


def _suffix(path: Path, allowed: tuple[str, ...], what: str, hint: str = "") -> str:
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in allowed:
        raise UserError(f"{path}: unknown {what} file type {suffix or '(none)'!r}; use {', '.join(allowed)}{hint}")
    if not path.is_file():
        kind = describe_path(path)
        raise UserError(f"{path}: " + ("no such file" if kind == "does not exist" else f"{kind}, not a {what} file"))
    return suffix


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise UserError(f"{path}: not a plain numeric .npy ({exc})") from None


def read_cloud(path: Path) -> np.ndarray:
    """(N, 3) float32 points from .ply / .pcd (open3d) or .npy; validated (non-empty, finite)."""
    path = Path(path)
    suffix = _suffix(path, CLOUD_SUFFIXES, "point-cloud", " (a depth image goes with --depth)")
    if suffix == ".npy":
        arr = _load_npy(path)
    else:
        import open3d as o3d

        # open3d reports unreadable files on its own console; keep the CLI's output to our one line
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            pcd = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
        arr = np.asarray(pcd.points)
        if arr.shape[0] == 0:
            raise UserError(f"{path}: the cloud is empty (0 points read; is it a valid {suffix} file?)")
    return check_cloud(arr, str(path))


def read_depth(path: Path) -> np.ndarray:
    """(H, W) depth from a 16-bit single-channel PNG (uint16) or a .npy (uint16 or float)."""
    path = Path(path)
    suffix = _suffix(path, DEPTH_SUFFIXES, "depth-image", " (a point cloud goes with --cloud)")
    if suffix == ".npy":
        return check_depth(_load_npy(path), str(path))
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            mode = im.mode
            arr = np.array(im)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise UserError(f"{path}: not a readable PNG ({type(exc).__name__})") from None
    if mode.startswith("I;16"):
        arr = arr.astype(np.uint16, copy=False)
    elif mode == "I" and arr.size and arr.min() >= 0 and arr.max() < 65536:
        arr = arr.astype(np.uint16)  # pillow opens some 16-bit greyscale PNGs as 32-bit integers
    else:
        raise UserError(f"{path}: PNG mode {mode} ({arr.dtype}, shape {arr.shape}); depth must be a single-channel "
                        "16-bit PNG (uint16, units of --depth-scale)")
    return check_depth(arr, str(path))


def read_mask(path: Path) -> np.ndarray:
    """(H, W) bool workspace mask from a PNG or .npy; nonzero pixels are inside the workspace."""
    path = Path(path)
    suffix = _suffix(path, MASK_SUFFIXES, "mask")
    if suffix == ".npy":
        arr = _load_npy(path)
    else:
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(path) as im:
                arr = np.array(im)
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
            raise UserError(f"{path}: not a readable PNG ({type(exc).__name__})") from None
    if arr.ndim != 2 or arr.dtype.kind not in "biuf":
        raise UserError(f"{path}: mask has shape {arr.shape} and dtype {arr.dtype}; pass one single-channel (H, W) image")
    return arr != 0


def parse_intrinsics(text: str) -> np.ndarray:
    """``K.npy`` (3×3, or the 4 numbers) or ``fx,fy,cx,cy``."""
    text = str(text).strip()
    if text.lower().endswith(".npy"):
        path = Path(text)
        if not path.is_file():
            kind = describe_path(path)
            why = "no such intrinsics file" if kind == "does not exist" else f"{kind}, not an intrinsics file"
            raise UserError(f"{path}: {why}")
        return as_intrinsics(_load_npy(path), str(path))
    parts = [p for p in text.replace(" ", ",").split(",") if p]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise UserError(f"intrinsics {text!r}: pass a 3x3 K.npy file or four numbers fx,fy,cx,cy") from None
    if len(values) != 4:
        raise UserError(f"intrinsics {text!r} hold {len(values)} numbers; pass four (fx,fy,cx,cy) or a 3x3 K.npy file")
    return as_intrinsics(values, "intrinsics")
