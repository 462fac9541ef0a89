"""Reading and writing the file formats optical-flow practitioners exchange.

Flow arrays are float32 (H, W, 2) in pixels, channel 0 = x (right), channel 1 = y (down); validity masks
are bool (H, W); images are uint8 (H, W, 3) RGB. Formats:

* Middlebury ``.flo`` (FlyingChairs, Sintel): magic 202021.25, int32 width, int32 height, float32 u, v
  interleaved row-major; components above 1e9 in magnitude mean "unknown".
* KITTI 16-bit PNG: R = u, G = v, B = valid, value = (raw - 2**15) / 64. Read with pypng, which keeps all
  16 bits (Pillow and several other image libraries silently reduce 16-bit RGB to 8 bits).
* PFM (FlyingThings3D): ``PF``/``Pf`` header, rows stored bottom-up, endianness from the sign of the scale.

Every malformed input raises :class:`FlowFormatError` naming the file and what is wrong.
"""

from __future__ import annotations

import contextlib
import contextvars
import io
import os
import re
import warnings
from pathlib import Path

import numpy as np
import png
from PIL import Image, UnidentifiedImageError

from .outputs import OutputFolder, atomic_write

__all__ = [
    "FLOW_FORMATS",
    "FLOW_SUFFIXES",
    "FlowFormatError",
    "pixels_text",
    "read_flow",
    "write_flow",
    "flow_bytes",
    "read_image",
    "image_bytes",
    "write_image",
    "read_sintel_mask",
]

# The per-pair flow outputs of the commands that write flow (infer, corpus), and the file-name suffix of each
# (after the first frame's stem); "visible" is the forward-backward visibility mask written beside them.
FLOW_FORMATS = ("flo", "kitti", "color")
FLOW_SUFFIXES = {"flo": ".flo", "kitti": "_kitti.png", "color": "_flow.png", "visible": "_visible.png"}

FLO_MAGIC = np.float32(202021.25)
FLO_UNKNOWN = 1e9
KITTI_SCALE = 64.0
KITTI_OFFSET = 2**15
KITTI_MAX = (2**16 - 1 - KITTI_OFFSET) / KITTI_SCALE  # 511.98 px
KITTI_MIN = -KITTI_OFFSET / KITTI_SCALE  # -512 px
MAX_SIDE = 1 << 15  # no optical-flow benchmark comes near 32768 px; larger means a corrupt header
# Decoded images (and video frames) larger than this many pixels are refused before their pixels are decoded
# (an 8K frame is 33 Mpx; a 10000x10000 PNG of 27 KB would otherwise take gigabytes). Set NCCFLOW_MAX_PIXELS to
# change it; a value that is not a positive whole number is refused when an image is read (max_pixels()).
DEFAULT_MAX_PIXELS = 50_000_000
_FOLDER: contextvars.ContextVar = contextvars.ContextVar("nccflow_output_folder", default=None)


def _env_max_pixels() -> int | None:
    text = os.environ.get("NCCFLOW_MAX_PIXELS")
    if text is None:
        return DEFAULT_MAX_PIXELS
    try:
        value = int(text.strip().replace("_", ""))
    except ValueError:
        return None
    return value if value > 0 else None


MAX_PIXELS = _env_max_pixels() or DEFAULT_MAX_PIXELS  # the value at import (max_pixels() reads it at each use)


def max_pixels() -> int:
    """The pixel limit per image or video frame: ``NCCFLOW_MAX_PIXELS`` (default 50 Mpx), read now; raises
    :class:`FlowFormatError` naming the variable when it is not a positive whole number."""
    value = _env_max_pixels()
    if value is None:
        raise FlowFormatError(f"NCCFLOW_MAX_PIXELS={os.environ.get('NCCFLOW_MAX_PIXELS')!r}: expected a positive whole "
                              "number of pixels per image (default 50000000)")
    return value


class FlowFormatError(ValueError):
    """A flow, image or mask file is missing, truncated or not in the expected format."""


def _check_exists(path: Path) -> None:
    if not path.exists():
        raise FlowFormatError(f"{path}: no such file")
    if not path.is_file():
        raise FlowFormatError(f"{path}: not a regular file")
    if path.stat().st_size == 0:
        raise FlowFormatError(f"{path}: file is empty")


def _check_dims(path: Path, width: int, height: int) -> None:
    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE):
        raise FlowFormatError(f"{path}: absurd dimensions {width}x{height} in header (corrupt file?)")


# ----------------------------------------------------------------------------------------------- .flo
def _read_flo(path: Path) -> tuple[np.ndarray, np.ndarray]:
    data = path.read_bytes()
    if len(data) < 12:
        raise FlowFormatError(f"{path}: truncated .flo header ({len(data)} bytes, expected at least 12)")
    magic = np.frombuffer(data, "<f4", 1, 0)[0]
    if magic != FLO_MAGIC:
        raise FlowFormatError(f"{path}: wrong magic number {magic!r} for .flo (expected 202021.25)")
    width, height = (int(v) for v in np.frombuffer(data, "<i4", 2, 4))
    _check_dims(path, width, height)
    expected = 12 + width * height * 8
    if len(data) != expected:
        raise FlowFormatError(
            f"{path}: .flo of {width}x{height} needs {expected} bytes, file has {len(data)} (truncated?)"
        )
    flow = np.frombuffer(data, "<f4", width * height * 2, 12).reshape(height, width, 2).astype(np.float32)
    valid = np.isfinite(flow).all(-1) & (np.abs(flow) <= FLO_UNKNOWN).all(-1)
    flow = np.where(valid[..., None], flow, 0.0).astype(np.float32)
    return flow, valid


def _flo_bytes(flow: np.ndarray, valid: np.ndarray | None, name: str) -> bytes:
    out = flow.astype("<f4", copy=True)
    if valid is not None:
        out[~valid] = 1e10  # Middlebury's UNKNOWN_FLOW value
    height, width = flow.shape[:2]
    return np.array([FLO_MAGIC], "<f4").tobytes() + np.array([width, height], "<i4").tobytes() + out.tobytes()


# ----------------------------------------------------------------------------------------- KITTI PNG
def _read_kitti_png(path: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        width, height, rows, info = png.Reader(filename=str(path)).read()
        _check_dims(path, width, height)
        if info.get("bitdepth") != 16 or info.get("planes") != 3 or info.get("palette"):
            raise FlowFormatError(
                f"{path}: KITTI flow PNG must be 16-bit RGB, found bit depth {info.get('bitdepth')} with "
                f"{info.get('planes')} channel(s)"
            )
        raw = np.vstack([np.asarray(r, dtype=np.uint16) for r in rows]).reshape(height, width, 3)
    except FlowFormatError:
        raise
    except Exception as e:  # pypng raises its own FormatError / ChunkError / EOFError for broken files
        raise FlowFormatError(f"{path}: unreadable PNG ({type(e).__name__}: {e})") from e
    flow = (raw[..., :2].astype(np.float32) - KITTI_OFFSET) / KITTI_SCALE
    valid = raw[..., 2] > 0
    flow[~valid] = 0.0
    return flow, valid


def _kitti_bytes(flow: np.ndarray, valid: np.ndarray | None, name: str) -> bytes:
    height, width = flow.shape[:2]
    if valid is None:
        valid = np.ones((height, width), bool)
    clipped = valid & ((flow < KITTI_MIN) | (flow > KITTI_MAX)).any(-1)
    if clipped.any():
        warnings.warn(
            f"{name}: {int(clipped.sum())} valid pixel(s) exceed the KITTI PNG range "
            f"[{KITTI_MIN}, {KITTI_MAX:.2f}] px and were clipped",
            stacklevel=4,
        )
    raw = np.empty((height, width, 3), np.uint16)
    scaled = np.clip(np.round(flow.astype(np.float64) * KITTI_SCALE + KITTI_OFFSET), 0, 2**16 - 1)
    raw[..., :2] = np.where(valid[..., None], scaled, 0)
    raw[..., 2] = valid.astype(np.uint16)
    buf = io.BytesIO()
    png.Writer(width, height, bitdepth=16, greyscale=False).write(buf, raw.reshape(height, width * 3))
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------- PFM
def _read_pfm(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with open(path, "rb") as f:
        header = f.readline().rstrip()
        if header not in (b"PF", b"Pf"):
            raise FlowFormatError(f"{path}: not a PFM file (header {header[:16]!r}, expected b'PF' or b'Pf')")
        channels = 3 if header == b"PF" else 1
        dims = f.readline()
        match = re.match(rb"^\s*(\d+)\s+(\d+)\s*$", dims)
        if not match:
            raise FlowFormatError(f"{path}: malformed PFM dimension line {dims[:32]!r}")
        width, height = int(match.group(1)), int(match.group(2))
        _check_dims(path, width, height)
        try:
            scale = float(f.readline().strip())
        except ValueError as e:
            raise FlowFormatError(f"{path}: malformed PFM scale line") from e
        if scale == 0:
            raise FlowFormatError(f"{path}: PFM scale is 0 (its sign gives the byte order)")
        endian = "<" if scale < 0 else ">"
        count = width * height * channels
        data = f.read()
    if len(data) != count * 4:
        raise FlowFormatError(
            f"{path}: PFM of {width}x{height}x{channels} needs {count * 4} data bytes, found {len(data)}"
        )
    if channels < 2:
        raise FlowFormatError(f"{path}: single-channel PFM cannot hold a flow (needs at least 2 channels)")
    arr = np.frombuffer(data, endian + "f4").reshape(height, width, channels)[::-1]
    flow = np.ascontiguousarray(arr[..., :2], dtype=np.float32)
    valid = np.isfinite(flow).all(-1)
    flow[~valid] = 0.0
    return flow, valid


def _pfm_bytes(flow: np.ndarray, valid: np.ndarray | None, name: str) -> bytes:
    height, width = flow.shape[:2]
    out = np.zeros((height, width, 3), "<f4")
    out[..., :2] = flow
    if valid is not None:
        out[~valid, :2] = np.nan
    return b"PF\n%d %d\n-1.0\n" % (width, height) + np.ascontiguousarray(out[::-1]).tobytes()


_READERS = {".flo": _read_flo, ".png": _read_kitti_png, ".pfm": _read_pfm}
# The encoders by extension and by the name of a per-pair format (FLOW_FORMATS' "flo" and "kitti").
_ENCODERS = {".flo": _flo_bytes, ".png": _kitti_bytes, ".pfm": _pfm_bytes}
_FORMAT_SUFFIX = {"flo": ".flo", "kitti": ".png", "pfm": ".pfm"}


def read_flow(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read an optical-flow file, choosing the format by extension.

    Args:
        path: a ``.flo`` (Middlebury), ``.png`` (KITTI 16-bit) or ``.pfm`` (FlyingThings3D) file.

    Returns:
        ``(flow, valid)``: flow float32 (H, W, 2) in pixels (channel 0 = x right, 1 = y down), zero where
        invalid; valid bool (H, W).

    Raises:
        FlowFormatError: missing, empty, truncated or malformed file, or an unknown extension.
    """
    path = Path(path)
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise FlowFormatError(f"{path}: unknown flow extension {path.suffix!r} (expected .flo, .png or .pfm)")
    _check_exists(path)
    return reader(path)


def _open_output(path: Path):
    """The atomic writer of an output (:mod:`nccflow.core.outputs`): through the :class:`OutputFolder` of the call
    when :func:`write_flow` / :func:`write_image` got one, else :func:`nccflow.core.outputs.atomic_write`."""
    folder = _FOLDER.get()
    return folder.atomic(path) if folder is not None else atomic_write(path)


@contextlib.contextmanager
def _writing_into(folder):
    token = _FOLDER.set(folder)
    try:
        yield
    finally:
        _FOLDER.reset(token)


def flow_bytes(flow: np.ndarray, fmt: str, valid: np.ndarray | None = None, name: str = "flow") -> bytes:
    """A flow field encoded as the file :func:`write_flow` writes: ``fmt`` ``"flo"`` (Middlebury), ``"kitti"``
    (16-bit PNG) or ``"pfm"``.

    Args:
        flow: (H, W, 2) array in pixels, channel 0 = x, 1 = y.
        fmt: the format. valid: optional bool (H, W); invalid pixels, and pixels whose flow is NaN or infinite,
            are stored as "unknown" (1e10 in .flo, B = 0 in KITTI PNG, NaN in PFM).
        name: what a message names (the file).

    Raises:
        FlowFormatError: an unknown format or an empty (0 x W or H x 0) flow. ValueError: shapes that are not
        (H, W, 2) and (H, W).

    ``.flo`` and ``.pfm`` round-trip exactly (float32); KITTI PNG quantises to 1/64 px and clips to
    [-512, 511.98] px, warning with the number of clipped pixels.
    """
    encoder = _ENCODERS.get(_FORMAT_SUFFIX.get(fmt, ""))
    if encoder is None:
        raise FlowFormatError(f"{name}: unknown flow format {fmt!r} (expected one of {sorted(_FORMAT_SUFFIX)})")
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"write_flow({name}): flow must have shape (H, W, 2), got {flow.shape}")
    if flow.shape[0] == 0 or flow.shape[1] == 0:
        raise FlowFormatError(f"{name}: refusing to write an empty {flow.shape[0]}x{flow.shape[1]} flow "
                              "(no format can hold it)")
    if valid is not None:
        valid = np.asarray(valid, bool)
        if valid.shape != flow.shape[:2]:
            raise ValueError(f"write_flow({name}): valid must have shape {flow.shape[:2]}, got {valid.shape}")
    # A non-finite vector is unknown in every format (KITTI's PNG would otherwise store NaN as a valid -512 px).
    finite = np.isfinite(flow).all(-1)
    if not finite.all():
        valid = finite if valid is None else valid & finite
        flow = np.where(finite[..., None], flow, 0.0)
    return encoder(flow.astype(np.float32), valid, name)


def write_flow(path: str | os.PathLike, flow: np.ndarray, valid: np.ndarray | None = None, *,
               folder: OutputFolder | None = None) -> None:
    """Write a flow field, choosing the format by extension (``.flo``, KITTI ``.png``, ``.pfm``), encoded by
    :func:`flow_bytes` (see there for ``flow`` (H, W, 2) px and ``valid`` (H, W) bool).

    Raises:
        FlowFormatError: an unknown extension or an empty (0 x W or H x 0) flow.

    The file is written atomically (temporary name, fsync, rename; never through a link): through ``folder``
    (an :class:`~nccflow.core.outputs.OutputFolder`, which records it in its manifest) when given.
    """
    path = Path(path)
    fmt = {suffix: fmt for fmt, suffix in _FORMAT_SUFFIX.items()}.get(path.suffix.lower())
    if fmt is None:
        raise FlowFormatError(f"{path}: unknown flow extension {path.suffix!r} (expected .flo, .png or .pfm)")
    data = flow_bytes(flow, fmt, valid, str(path))
    with _writing_into(folder), _open_output(path) as f:
        f.write(data)


def pixels_text(count: int) -> str:
    """A pixel count for a message: ``12.3 Mpx`` from 0.1 Mpx up, else the exact count (``3072 px``), so that a
    small limit never reads as 0 Mpx."""
    return f"{count / 1e6:.3g} Mpx" if count >= 100_000 else f"{count} px"


def _too_large(path: Path, what: str, limit: int) -> FlowFormatError:
    return FlowFormatError(f"{path}: {what} exceeds the limit of {_limit_text(limit)} per image (a decompression "
                           "bomb, or set NCCFLOW_MAX_PIXELS to allow larger images)")


def _limit_text(limit: int) -> str:
    return f"{limit / 1e6:g} Mpx" + (f" ({limit} px)" if limit < 100_000 else "")


def _open_image(path: Path, max_pixels: int | None = None) -> Image.Image:
    """Open and decode an image, refusing one of more than ``max_pixels`` (default :data:`MAX_PIXELS`)
    pixels before decoding it."""
    _check_exists(path)
    limit = _limit() if max_pixels is None else max_pixels
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(path)
            w, h = img.size
            if w * h > limit:
                raise _too_large(path, f"its {w}x{h} pixels ({pixels_text(w * h)})", limit)
            img.load()
    except Image.DecompressionBombError as e:
        raise _too_large(path, f"its size ({e})", limit) from e
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise FlowFormatError(f"{path}: not a readable image ({e})") from e
    return img


def _limit() -> int:
    return max_pixels()


def read_image(path: str | os.PathLike, max_pixels: int | None = None) -> np.ndarray:
    """Read a PNG, JPEG or PPM image as uint8 (H, W, 3) RGB; grey images are expanded to 3 channels.

    16-bit images are reduced to 8 bits by keeping the high byte; alpha is dropped. An image of more than
    ``max_pixels`` pixels (default :data:`MAX_PIXELS`, from ``NCCFLOW_MAX_PIXELS``) is refused with a
    :class:`FlowFormatError` before it is decoded.
    """
    path = Path(path)
    img = _open_image(path, max_pixels)
    if img.mode in ("I;16", "I;16B", "I;16L", "I"):
        arr = np.asarray(img).astype(np.uint32)
        arr = (arr >> 8).clip(0, 255).astype(np.uint8)
        return np.repeat(arr[..., None], 3, axis=2)
    return np.asarray(img.convert("RGB"), dtype=np.uint8).copy()


def image_bytes(image: np.ndarray, fmt: str = "PNG", name: str = "image") -> bytes:
    """A uint8 (H, W, 3) RGB or (H, W) grey image encoded by Pillow as ``fmt`` (``"PNG"``, ``"JPEG"``, ...), as
    :func:`write_image` writes it; ``name`` is what a message names. Raises ValueError for another array."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"write_image({name}): expected uint8 (H, W[, 3]), got {image.dtype} {image.shape}")
    # Encoded in memory first: Pillow writes a real file's descriptor directly and ignores short writes, so a
    # full disk would leave a truncated image; Python's file object raises on them.
    data = io.BytesIO()
    Image.fromarray(image).save(data, format=fmt)
    return data.getvalue()


def write_image(path: str | os.PathLike, image: np.ndarray, *, folder: OutputFolder | None = None) -> None:
    """Write a uint8 (H, W, 3) RGB or (H, W) grey image; the format follows the extension (:func:`image_bytes`).
    Written atomically, through ``folder`` when given, as :func:`write_flow`."""
    path = Path(path)
    fmt = Image.registered_extensions().get(path.suffix.lower())
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"write_image({path}): expected uint8 (H, W[, 3]), got {image.dtype} {image.shape}")
    if fmt is None:
        raise FlowFormatError(f"{path}: unknown image extension {path.suffix!r}")
    data = image_bytes(image, fmt, str(path))
    with _writing_into(folder), _open_output(path) as f:
        f.write(data)


def read_sintel_mask(path: str | os.PathLike) -> np.ndarray:
    """Read a Sintel ``occlusions/`` or ``invalid/`` PNG as bool (H, W), True where the pixel is marked
    (255 = occluded, resp. invalid, in the official files)."""
    path = Path(path)
    img = _open_image(path)
    arr = np.asarray(img.convert("L"))
    return arr > 127
