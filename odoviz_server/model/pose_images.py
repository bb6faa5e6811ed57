"""Pose images: reading (with Bayer demosaicing), fitting to a size, placeholders, a JPEG cache.

Images are RGB uint8 (H, W, 3) everywhere in this module. Raw RobotCar PNGs are single-channel
Bayer mosaics; the parser names each camera's pattern in a ``bayer_patterns`` class attribute
(camera -> ``"GBRG"`` etc.); parsers without it have no raw images.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from odoviz_server.errors import ConfError, LimitError, NotFoundError, ParseError, PathError
from odoviz_server.io import pending
from odoviz_server.io.image_size import image_size
from odoviz_server.model.bytes_lru import BytesLRU
from odoviz_server.model.trajectory_store import LoadedTrajectory
from odoviz_server.settings import DEFAULT_MAX_IMAGE_PIXELS

#: Bayer pattern (sensor order of the top-left 2×2 cell, row by row) -> OpenCV conversion. OpenCV
#: names its codes from the second row and column of the mosaic, so a GBRG sensor is "BayerGR".
BAYER_TO_RGB = {
    "RGGB": cv2.COLOR_BayerBG2RGB,
    "BGGR": cv2.COLOR_BayerRG2RGB,
    "GBRG": cv2.COLOR_BayerGR2RGB,
    "GRBG": cv2.COLOR_BayerGB2RGB,
}
#: Size of a placeholder when no max_size is asked for: (width, height), pixels.
PLACEHOLDER_SIZE = (640, 480)
JPEG_QUALITY = 90


# -- reading ---------------------------------------------------------------------------------------
def load_image(path: Path, bayer: str | None, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """The image at ``path`` as (H, W, 3) RGB uint8.

    Single-channel 8- or 16-bit images are demosaiced when ``bayer`` names their pattern (see
    :data:`BAYER_TO_RGB`), else repeated to 3 grey channels; colour images (e.g. a pre-rectified
    ``.jpg``) ignore ``bayer``; alpha is dropped; 16-bit values are scaled by 255/65535. Its size is
    read from the header first (:func:`check_pixels`): nothing over ``max_pixels`` is decoded.

    Raises:
        NotFoundError: no such file.
        LimitError: more than ``max_pixels`` pixels (``Settings.max_image_pixels``).
        ParseError: OpenCV cannot decode it, or its pixel type is not 8/16-bit with 1, 3 or 4 channels.
        ConfError: ``bayer`` is not one of :data:`BAYER_TO_RGB`.
    """
    if bayer is not None and bayer not in BAYER_TO_RGB:
        raise ConfError(f"unknown Bayer pattern {bayer!r} (known: {', '.join(BAYER_TO_RGB)})")
    if not pending.ensure(path):  # a demo image not rendered yet is made now (io/pending.py)
        raise NotFoundError(f"{path}: no such image file")
    check_pixels(path, max_pixels)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ParseError(path, "not an image OpenCV can decode")
    return to_rgb8(raw, bayer, path)


def check_pixels(path: Path, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> tuple[int, int]:
    """(width, height) of the image file ``path`` from its header, when it has at most ``max_pixels``.

    Raises:
        LimitError (413): more pixels, naming the limit and ``Settings.max_image_pixels``.
        ParseError: a header that cannot be read (a format :mod:`odoviz_server.io.image_size` does not know).
    """
    try:
        width, height = image_size(path)
    except OSError:
        raise NotFoundError(f"{path.name}: cannot open the image file") from None
    if width * height > max_pixels:
        raise LimitError(f"image {path.name!r} ({width}x{height} = {width * height} pixels)", max_pixels,
                         "max_image_pixels", "ODOVIZ_MAX_IMAGE_PIXELS", "pixels")
    return width, height


def to_rgb8(raw: np.ndarray, bayer: str | None, path: Path | str = "<image>") -> np.ndarray:
    """A decoded image as cv2.imread gives it ((H, W) or (H, W, C) BGR[A], uint8 or uint16) to RGB uint8."""
    if raw.dtype not in (np.uint8, np.uint16):
        raise ParseError(path, f"unsupported pixel type {raw.dtype} (8- or 16-bit expected)")
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[:, :, 0]
    if raw.ndim == 2:
        rgb = cv2.cvtColor(raw, BAYER_TO_RGB[bayer]) if bayer else cv2.cvtColor(raw, cv2.COLOR_GRAY2RGB)
    elif raw.ndim == 3 and raw.shape[2] in (3, 4):
        rgb = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB if raw.shape[2] == 3 else cv2.COLOR_BGRA2RGB)
    else:
        raise ParseError(path, f"unsupported image shape {raw.shape}")
    if rgb.dtype == np.uint16:
        rgb = np.rint(rgb / 257.0).astype(np.uint8)
    return rgb


def fit(image: np.ndarray, max_size: int | None) -> np.ndarray:
    """``image`` shrunk (never enlarged, aspect kept, area interpolation) so that its longer side is at
    most ``max_size`` pixels; the same array when it already fits or ``max_size`` is None."""
    if max_size is None:
        return image
    if max_size < 1:
        raise ConfError(f"max_size must be >= 1, got {max_size}")
    h, w = image.shape[:2]
    if max(h, w) <= max_size:
        return image
    s = max_size / max(h, w)
    return cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def placeholder(name: str, max_size: int | None = None, reason: str = "no image") -> np.ndarray:
    """A grey (H, W, 3) RGB image saying ``reason`` and the expected file ``name`` (cut from the left
    to fit), :data:`PLACEHOLDER_SIZE` or fitted to ``max_size``."""
    w, h = PLACEHOLDER_SIZE
    image = np.full((h, w, 3), 60, np.uint8)
    _centred_text(image, reason, h // 2 - 10, 1.6, 3)
    shown = name
    while shown and cv2.getTextSize(shown, cv2.FONT_HERSHEY_SIMPLEX, 0.6, 1)[0][0] > w - 20:
        shown = "..." + shown[4:]
    _centred_text(image, shown, h // 2 + 40, 0.6, 1)
    return fit(image, max_size)


def _centred_text(image: np.ndarray, text: str, baseline: int, scale: float, thickness: int) -> None:
    (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    cv2.putText(image, text, ((image.shape[1] - tw) // 2, baseline), cv2.FONT_HERSHEY_SIMPLEX, scale,
                (220, 220, 220), thickness, cv2.LINE_AA)


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """JPEG bytes of an (H, W, 3) RGB uint8 image."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 3-channel image
        raise ParseError("<image>", "JPEG encoding failed")
    return bytes(buf)


# -- pose images -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PoseImageRef:
    """Where a pose's image should be.

    Attributes:
        camera: the camera variant, None when the trajectory has none.
        path: absolute path the parser names (the file may be missing), None when the pose has no image.
        name: what to show for it (the path's name, or why there is none).
        bayer: the camera's Bayer pattern, None for colour or grey images.
    """

    camera: str | None
    path: Path | None
    name: str
    bayer: str | None

    @property
    def exists(self) -> bool:
        return self.path is not None and pending.ensure(self.path)


def cameras_of(loaded: LoadedTrajectory) -> tuple[str, ...]:
    """The cameras a pose image may be asked for: the trajectory's, then the parser's others."""
    return tuple(dict.fromkeys([*loaded.trajectory.cameras, *loaded.parser.cameras]))


def default_camera(loaded: LoadedTrajectory) -> str | None:
    """The conf's ``camera`` when the trajectory has its images, else its first camera, else None."""
    cams = loaded.trajectory.cameras
    chosen = loaded.conf.get("camera")
    if isinstance(chosen, str) and chosen in cams:
        return chosen
    return cams[0] if cams else None


def pose_image_ref(loaded: LoadedTrajectory, index: int, camera: str | None,
                   data_root: Path | None = None) -> PoseImageRef:
    """Resolve the image of pose ``index`` (0-based position) for ``camera`` (None: :func:`default_camera`).

    Raises:
        ConfError: index out of range, or a camera the trajectory and its parser do not have.
        PathError: the parser names a file outside ``data_root`` (e.g. an NVM image name with ``..``),
            or outside the opener the trajectory was loaded through (``loaded.files``), e.g. an
            image that is a symlink leading out of the data root.
    """
    n = len(loaded.trajectory)
    if not 0 <= index < n:
        raise ConfError(f"pose index {index} out of range: the trajectory has {n} poses")
    known = cameras_of(loaded)
    if camera is not None and camera not in known:
        raise ConfError(f"unknown camera {camera!r}; cameras: {', '.join(known) or 'none'}")
    camera = default_camera(loaded) if camera is None else camera
    if camera is None:
        return PoseImageRef(None, None, "this trajectory has no images", None)
    path = loaded.parser_instance().image_path(loaded.trajectory, index, camera)
    if path is None:
        return PoseImageRef(camera, None, f"pose {index} has no {camera} image", None)
    if data_root is not None and not path.resolve().is_relative_to(data_root.resolve()):
        raise PathError(f"image of pose {index} ({camera}) lies outside the data root")
    if loaded.files.confined and not loaded.files.inside(path):
        raise PathError(f"image of pose {index} ({camera}) leads outside {loaded.files.label}")
    bayer = getattr(loaded.parser, "bayer_patterns", {}).get(camera)
    return PoseImageRef(camera, path, path.name, bayer)


def pose_image(loaded: LoadedTrajectory, index: int, camera: str | None, max_size: int | None, *,
               data_root: Path | None = None) -> np.ndarray:
    """(H, W, 3) RGB uint8 image of pose ``index`` for ``camera`` (None: the default camera), fitted to
    ``max_size``; a :func:`placeholder` naming the expected file when it is missing or the pose has none.

    Raises:
        ConfError, PathError: as :func:`pose_image_ref`.
        ParseError: the file exists but cannot be decoded.
    """
    ref = pose_image_ref(loaded, index, camera, data_root)
    if ref.path is None or not ref.exists:
        return placeholder(ref.name, max_size)
    return fit(load_image(ref.path, ref.bayer), max_size)


# -- cache -----------------------------------------------------------------------------------------
class ImageCache(BytesLRU):
    """Encoded images keyed by file identity and rendering (path, mtime, size, Bayer pattern,
    max_size), at most ``max_bytes`` of them; a changed file changes its key."""

    def __init__(self, max_bytes: int = 64 << 20) -> None:
        super().__init__(max_bytes)

    @staticmethod
    def key(path: Path, bayer: str | None, max_size: int | None) -> tuple[object, ...] | None:
        """The key of ``path`` as it is now, None when it cannot be stat'ed."""
        try:
            st = path.stat()
        except OSError:
            return None
        return str(path.resolve()), st.st_mtime_ns, st.st_size, bayer, max_size


def pose_jpeg(ref: PoseImageRef, max_size: int | None, cache: ImageCache | None = None,
              max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS, key: tuple[object, ...] | None = None) -> bytes:
    """JPEG bytes of the existing image ``ref`` fitted to ``max_size``, through ``cache``.

    Args:
        key: ``ImageCache.key(ref.path, ref.bayer, max_size)`` where the caller has it already
            (a route that made its ETag from it), else it is computed here.
    Raises:
        NotFoundError: the file is missing. ParseError: it cannot be decoded.
        LimitError: it has more than ``max_pixels`` pixels (checked before decoding).
    """
    if ref.path is None:
        raise NotFoundError(ref.name)
    if key is None and cache is not None:
        key = ImageCache.key(ref.path, ref.bayer, max_size)
    if cache is not None and key is not None and (hit := cache.get(key)) is not None:
        return hit
    data = encode_jpeg(fit(load_image(ref.path, ref.bayer, max_pixels), max_size))
    if cache is not None and key is not None:
        cache.put(key, data)
    return data
