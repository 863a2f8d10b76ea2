"""Chessboard corner detection and plumb-line files.

Pixel convention: pixel centres at integer coordinates, ``(0, 0)`` is the centre of the top-left
pixel (as OpenCV; the corner positions OpenCV returns already use it).

A *pattern* is ``(columns, rows)`` of **inner** corners, as OpenCV's ``patternSize``: ``(9, 6)``
for the usual 10 x 7 square board.  Corners come in OpenCV order, row by row: ``rows`` rows of
``columns`` corners each.

Line files (:func:`load_lines` / :func:`save_lines`) are JSON: a list of lines, each a list of
``[x, y]`` points in pixels (at least 3 points per line).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

import cv2
import numpy as np

from unbend.errors import CalibrationError, ImageError

__all__ = [
    "detect_chessboard",
    "refine_corners",
    "corners_to_lines",
    "detect_images",
    "DetectionResult",
    "ImageDetection",
    "read_gray",
    "load_lines",
    "save_lines",
]

#: Flags of the first detector tried (the sector-based detector).
SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
#: Flags of the fallback (classic quad-based) detector.
CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
#: cornerSubPix termination: 100 iterations or a step below 1e-4 px.
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)


def _check_pattern(pattern) -> tuple[int, int]:
    ok = (
        isinstance(pattern, (tuple, list))
        and len(pattern) == 2
        and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in pattern)
        and all(v >= 2 for v in pattern)
    )
    if not ok:
        raise ValueError(
            f"expected pattern as (columns, rows) of inner corners, two integers >= 2, got {pattern!r}"
        )
    return int(pattern[0]), int(pattern[1])


def _to_gray_u8(image) -> np.ndarray:
    """Grey uint8 view of an image: (H, W), (H, W, 1), BGR (H, W, 3) or BGRA (H, W, 4).

    uint8 is used as is; uint16 is scaled by 1/257; floating point images are taken to be in
    [0, 1] and scaled by 255 (clipped).
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3 and img.shape[2] in (3, 4):
        pass
    elif img.ndim != 2:
        raise ValueError(
            f"expected a grey (H, W) or colour (H, W, 3|4) image, got shape {img.shape}"
        )
    if img.shape[0] < 8 or img.shape[1] < 8:
        raise ValueError(f"expected an image of at least 8 x 8 pixels, got shape {img.shape}")
    if img.dtype == np.uint8:
        pass
    elif img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif np.issubdtype(img.dtype, np.floating):
        if not np.isfinite(img).all():
            raise ValueError("expected a finite image, got NaN or inf values")
        img = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    else:
        raise ValueError(f"expected an image of dtype uint8, uint16 or float, got {img.dtype}")
    if img.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        img = cv2.cvtColor(np.ascontiguousarray(img), code)
    return np.ascontiguousarray(img)


def _subpix_half_windows(corners: np.ndarray, pattern: tuple[int, int]) -> np.ndarray:
    """cornerSubPix half window of every corner: 5 (an 11 x 11 window) scaled to the squares
    around it.

    A corner's half window is a quarter of the distance to its nearest neighbour in the grid
    (left, right, up or down), clamped to [2, 10], so its window (2 * half + 1 wide) never
    reaches a neighbouring corner.  Per corner rather than per board: a tilted or strongly
    distorted board has small squares on one side and large ones on the other (on synthetic
    renders tilted 45-60 degrees, 0.062 px RMS against 0.088 px with the board's smallest
    spacing for every corner; tests/test_detect.py).
    """
    cols, rows = pattern
    g = corners.reshape(rows, cols, 2)
    sp = np.full((rows, cols), np.inf)
    dr = np.linalg.norm(np.diff(g, axis=1), axis=-1)
    dc = np.linalg.norm(np.diff(g, axis=0), axis=-1)
    sp[:, :-1] = np.minimum(sp[:, :-1], dr)
    sp[:, 1:] = np.minimum(sp[:, 1:], dr)
    sp[:-1, :] = np.minimum(sp[:-1, :], dc)
    sp[1:, :] = np.minimum(sp[1:, :], dc)
    sp[~np.isfinite(sp)] = 0.0
    return np.clip(np.floor(sp.ravel() / 4.0), 2, 10).astype(int)


#: Largest Gaussian pre-blur (px sigma) of the image cornerSubPix refines on.  cornerSubPix is
#: biased towards pixel boundaries on sharp images (0.07 px RMS on synthetic renders); a
#: point-symmetric blur does not move an X-junction and brings that to 0.04 px (see
#: tests/test_detect.py).
SUBPIX_BLUR_SIGMA = 1.5
#: The pre-blur in proportion to the half window: ``sigma = min(SUBPIX_BLUR_SIGMA,
#: SUBPIX_BLUR_PER_HALF * half)``.  A blur wide against the squares mixes the neighbouring
#: edges into the X-junction: on synthetic renders (8x6 boards, noise 1 grey level) 1.5 px
#: gives 0.13-0.29 px RMS on 10-14 px squares, where 0.75-1.0 px gives 0.04-0.08 px; from
#: 20 px squares on 1.5 px is as good as any (tests/test_detect.py).
SUBPIX_BLUR_PER_HALF = 0.3


def subpix_blur_sigma(half: int) -> float:
    """The pre-blur (px sigma) for a cornerSubPix half window of ``half`` px."""
    return float(min(SUBPIX_BLUR_SIGMA, SUBPIX_BLUR_PER_HALF * half))


def refine_corners(gray, corners, pattern=(9, 6), blur_sigma: float | None = None) -> np.ndarray:
    """Refine chessboard corners with ``cv2.cornerSubPix``.

    Each corner's window is 11 x 11 scaled to the squares around it (half window = a quarter of
    the distance to its nearest grid neighbour, clamped to 2 .. 10), the criteria 100
    iterations / 1e-4 px, and the image is Gaussian-blurred first, by ``blur_sigma`` px (0: not;
    ``None``, the default: in proportion to the corner's window, :func:`subpix_blur_sigma`, at
    most 1.5 px).  Corners sharing a window size are refined in one ``cv2.cornerSubPix`` call.

    Parameters
    ----------
    gray : ndarray, see :func:`detect_chessboard`
    corners : array_like (N, 2) in OpenCV order, pixels, pixel centres at integer coordinates
    pattern : (columns, rows)

    Returns
    -------
    ndarray (N, 2) float64
    """
    pattern = _check_pattern(pattern)
    img = _to_gray_u8(gray)
    n = pattern[0] * pattern[1]
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    if c.shape != (n, 2):
        raise ValueError(f"expected corners of shape ({n}, 2) for pattern {pattern}, got shape {c.shape}")
    if blur_sigma is not None and not blur_sigma >= 0:
        raise ValueError(f"expected a non-negative blur_sigma or None, got {blur_sigma!r}")
    halves = _subpix_half_windows(c, pattern)
    out = c.copy()
    blurred: dict = {}
    for half in np.unique(halves):
        half = int(half)
        sigma = subpix_blur_sigma(half) if blur_sigma is None else float(blur_sigma)
        if sigma not in blurred:
            blurred[sigma] = cv2.GaussianBlur(img, (0, 0), sigma) if sigma > 0 else img
        m = halves == half
        r = cv2.cornerSubPix(blurred[sigma], c[m].reshape(-1, 1, 2).astype(np.float32),
                             (half, half), (-1, -1), SUBPIX_CRITERIA)
        out[m] = r.reshape(-1, 2)
    return out


def detect_chessboard(gray, pattern=(9, 6), method: str = "auto", refine: bool = False) -> Optional[np.ndarray]:
    """Find the inner corners of a chessboard.

    Tries ``cv2.findChessboardCornersSB`` with ``CALIB_CB_EXHAUSTIVE | CALIB_CB_ACCURACY`` first;
    if that fails, ``cv2.findChessboardCorners`` (adaptive threshold, normalised image) refined
    by :func:`refine_corners` (``cv2.cornerSubPix``, 11 x 11 window scaled to the square size,
    100 iterations / 1e-4 px, on a copy blurred in proportion to the window, at most sigma 1.5 px).

    Accuracy (tests/test_detect.py): on synthetic renders with distortion, SB is 0.02-0.03 px
    RMS on fronto-parallel and mildly tilted views but biased under strong perspective (0.09 and
    0.15 px RMS at 25-40 degrees tilt); the classic path and ``refine=True`` give 0.03-0.06 px on
    the same views.  On the OpenCV ``left*.jpg`` images, the README protocol
    (``cv2.calibrateCamera`` on even detections, held-out straightness of odd ones) gives
    0.094 px with plain SB corners and 0.080 px with ``refine=True``.  ``refine`` is off by
    default so the results match plain OpenCV SB, as the figures in ``shared/data/README.md``.

    Parameters
    ----------
    gray : ndarray
        ``(H, W)`` grey or ``(H, W, 3|4)`` BGR(A) image; uint8, uint16, or float in [0, 1].
    pattern : (columns, rows)
        Inner corners per row and per column (OpenCV ``patternSize``).
    method : {"auto", "sb", "classic"}
        ``"auto"`` = SB then classic; the others use one detector only.
    refine : bool
        Also refine SB corners with :func:`refine_corners`.

    Returns
    -------
    ndarray of shape (columns * rows, 2), float64, or None
        Corner positions in pixels, pixel centres at integer coordinates (OpenCV convention),
        in OpenCV order (row by row); ``None`` if the pattern was not found.
    """
    pattern = _check_pattern(pattern)
    if method not in ("auto", "sb", "classic"):
        raise ValueError(f"expected method 'auto', 'sb' or 'classic', got {method!r}")
    img = _to_gray_u8(gray)
    n = pattern[0] * pattern[1]
    if method in ("auto", "sb"):
        ok, corners = cv2.findChessboardCornersSB(img, pattern, flags=SB_FLAGS)
        if ok and corners is not None and corners.shape[0] == n:
            c = corners.reshape(n, 2).astype(np.float64)
            return refine_corners(img, c, pattern) if refine else c
        if method == "sb":
            return None
    ok, corners = cv2.findChessboardCorners(img, pattern, flags=CLASSIC_FLAGS)
    if not ok or corners is None or corners.shape[0] != n:
        return None
    return refine_corners(img, corners.reshape(n, 2), pattern)


def corners_to_lines(corners, pattern=(9, 6)) -> list[np.ndarray]:
    """Split chessboard corners into plumb lines: every row, then every column.

    Parameters
    ----------
    corners : array_like, shape (columns * rows, 2) (or OpenCV's (N, 1, 2))
        Corners in OpenCV order (row by row), pixels, pixel centres at integer coordinates.
    pattern : (columns, rows)

    Returns
    -------
    list of ndarray
        ``rows`` lines of ``columns`` points (the rows, top to bottom in board order), followed
        by ``columns`` lines of ``rows`` points (the columns); float64 copies.
    """
    cols, rows = _check_pattern(pattern)
    c = np.asarray(corners, dtype=np.float64)
    if c.ndim == 3 and c.shape[1] == 1:
        c = c[:, 0, :]
    if c.shape != (cols * rows, 2):
        raise ValueError(
            f"expected corners of shape ({cols * rows}, 2) for pattern {pattern}, got shape {c.shape}"
        )
    g = c.reshape(rows, cols, 2)
    return [g[r].copy() for r in range(rows)] + [g[:, k].copy() for k in range(cols)]


# ---------------------------------------------------------------------------------------------
# many images
# ---------------------------------------------------------------------------------------------


def chessboard_lines(corners, pattern=(9, 6), diagonals: bool = True, min_points: int = 3) -> list[np.ndarray]:
    """Plumb lines of one chessboard: its rows and columns and, with ``diagonals``,
    every diagonal and anti-diagonal of the corner grid with at least
    ``min_points`` corners.

    The corners of a planar grid on a diagonal are collinear in the scene and a
    projective camera keeps them collinear, so they are plumb lines too.  They
    constrain the correction in directions the rows and columns do not
    (measured on shared/data with unbend's R3P2, held-out straightness of rows
    and columns: lane camera 0.4247 -> 0.4176 px, below OpenCV's best 0.4203;
    opencv left 0.1044 -> 0.1069 px, OpenCV's best 0.1113).  Rows first, then
    columns (as :func:`corners_to_lines`), then diagonals.
    """
    cols, rows = _check_pattern(pattern)
    out = corners_to_lines(corners, (cols, rows))
    if not diagonals:
        return out
    g = np.asarray(corners, dtype=np.float64).reshape(rows, cols, 2)
    for s in range(-(rows - 1), cols):
        idx = [(i, i + s) for i in range(rows) if 0 <= i + s < cols]
        if len(idx) >= min_points:
            out.append(np.array([g[i, j] for i, j in idx]))
    for s in range(rows + cols - 1):
        idx = [(i, s - i) for i in range(rows) if 0 <= s - i < cols]
        if len(idx) >= min_points:
            out.append(np.array([g[i, j] for i, j in idx]))
    return out


@dataclass
class ImageDetection:
    """One image: its path, its (W, H) size and its corners (None if not found)."""

    path: str
    size: tuple[int, int]
    corners: Optional[np.ndarray]

    @property
    def found(self) -> bool:
        return self.corners is not None


@dataclass
class DetectionResult:
    """Result of :func:`detect_images`.

    Attributes
    ----------
    pattern : (columns, rows)
    image_size : (W, H)
        Size of the first readable image; every listed image has it.
    images : list of ImageDetection
        Every image of that size, in input order (found or not).
    skipped : list of (path, (W, H))
        Images of another size, when ``on_size_mismatch="skip"``.
    """

    pattern: tuple[int, int]
    image_size: Optional[tuple[int, int]]
    images: list[ImageDetection] = field(default_factory=list)
    skipped: list[tuple[str, tuple[int, int]]] = field(default_factory=list)

    @property
    def found(self) -> list[ImageDetection]:
        """The images whose pattern was found."""
        return [d for d in self.images if d.corners is not None]

    @property
    def not_found(self) -> list[str]:
        """Paths of the images where the pattern was not found."""
        return [d.path for d in self.images if d.corners is None]

    def corners(self) -> list[np.ndarray]:
        """Corner arrays of the found images, (N, 2) each, in input order."""
        return [d.corners for d in self.images if d.corners is not None]

    def lines(self) -> list[np.ndarray]:
        """Plumb lines (:func:`corners_to_lines`) of every found image, concatenated."""
        out: list[np.ndarray] = []
        for c in self.corners():
            out.extend(corners_to_lines(c, self.pattern))
        return out


def read_gray(path) -> np.ndarray:
    """Read an image file as grey uint8 ``(H, W)``; raise ImageError naming the path.

    Uses ``np.fromfile`` + ``cv2.imdecode`` so non-ASCII paths work everywhere.
    """
    p = Path(path)
    try:
        data = np.fromfile(str(p), dtype=np.uint8)
    except OSError as exc:
        raise ImageError(f"{p}: expected a readable image file, got {exc.strerror or exc}") from exc
    img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if data.size else None
    if img is None:
        raise ImageError(f"{p}: expected an image OpenCV can decode, got {data.size} bytes it cannot")
    return img


def detect_images(paths: Iterable, pattern=(9, 6), progress: Callable | None = None, *,
                  on_size_mismatch: str = "error", method: str = "auto",
                  refine: bool = False) -> DetectionResult:
    """Detect a chessboard in every image file.

    Parameters
    ----------
    paths : iterable of str or Path
    pattern : (columns, rows) of inner corners
    progress : callable(i, n, path), optional
        Called after each image with ``i`` the number of images done so far (1 .. n).
    on_size_mismatch : {"error", "skip"}
        What to do with an image whose size differs from the first readable image's:
        raise ImageError (naming the file and both sizes), or list it in ``skipped``.
    method, refine : passed to :func:`detect_chessboard`.

    Returns
    -------
    DetectionResult
        Corners in pixels, pixel centres at integer coordinates (OpenCV).  Images where the
        pattern is not found are listed (``not_found``), not errors.

    Raises
    ------
    ImageError
        An unreadable file (naming the path) or a size mismatch with ``"error"``.
    """
    pattern = _check_pattern(pattern)
    if on_size_mismatch not in ("error", "skip"):
        raise ValueError(f"expected on_size_mismatch 'error' or 'skip', got {on_size_mismatch!r}")
    if progress is not None and not callable(progress):
        raise ValueError(f"expected progress to be callable(i, n, path) or None, got {progress!r}")
    if isinstance(paths, (str, os.PathLike)):
        raise ValueError(f"expected a list of image paths, got a single path {str(paths)!r}")
    paths = [str(p) for p in paths]
    result = DetectionResult(pattern=pattern, image_size=None)
    n = len(paths)
    for i, path in enumerate(paths):
        img = read_gray(path)
        size = (int(img.shape[1]), int(img.shape[0]))
        if result.image_size is None:
            result.image_size = size
        if size != result.image_size:
            if on_size_mismatch == "error":
                first = result.images[0].path if result.images else paths[0]
                raise ImageError(
                    f"{path}: expected an image of {result.image_size[0]}x{result.image_size[1]} "
                    f"pixels like {first}, got {size[0]}x{size[1]}"
                )
            result.skipped.append((path, size))
        else:
            corners = detect_chessboard(img, pattern, method=method, refine=refine)
            result.images.append(ImageDetection(path=path, size=size, corners=corners))
        if progress is not None:
            progress(i + 1, n, path)
    return result


# ---------------------------------------------------------------------------------------------
# line files
# ---------------------------------------------------------------------------------------------


def _short(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_finite_number(v) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an integer too large for a float
        return False


def load_lines(path) -> list[np.ndarray]:
    """Read a line file: a JSON list of lines, each a list of ``[x, y]`` points in pixels.

    Pixel centres at integer coordinates (OpenCV convention).

    Returns
    -------
    list of ndarray, each (n, 2) float64, n >= 3

    Raises
    ------
    CalibrationError
        The file cannot be read, is not JSON, is not a non-empty list of lines, a line has fewer
        than 3 points, or a point is not two finite numbers.  The message names the file and
        the position, counting lines and points from 1, e.g.
        ``"lines.json: line 3 point 5: expected two finite numbers, got ['a', 1]"``.
    """
    name = str(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as exc:
        raise CalibrationError(f"{name}: expected a readable line file, got {exc.strerror or exc}") from exc
    try:
        data = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise CalibrationError(f"{name}: expected UTF-8 JSON, got undecodable bytes ({exc.reason})") from exc
    except json.JSONDecodeError as exc:
        raise CalibrationError(
            f"{name}: expected JSON, got a syntax error at line {exc.lineno} column {exc.colno}: {exc.msg}"
        ) from exc
    if not isinstance(data, list):
        raise CalibrationError(f"{name}: expected a list of lines, got {type(data).__name__}")
    if not data:
        raise CalibrationError(f"{name}: expected at least one line, got an empty list")
    lines = []
    for i, line in enumerate(data, start=1):
        if not isinstance(line, list):
            raise CalibrationError(f"{name}: line {i}: expected a list of [x, y] points, got {_short(line)}")
        if len(line) < 3:
            raise CalibrationError(f"{name}: line {i}: expected at least 3 points, got {len(line)}")
        for j, pt in enumerate(line, start=1):
            if not (isinstance(pt, list) and len(pt) == 2 and all(_is_finite_number(v) for v in pt)):
                raise CalibrationError(
                    f"{name}: line {i} point {j}: expected two finite numbers, got {_short(pt)}"
                )
        lines.append(np.array(line, dtype=np.float64))
    return lines


def save_lines(path, lines: Sequence) -> None:
    """Write a line file atomically (temporary file in the same directory, then ``os.replace``).

    Parameters
    ----------
    path : str or Path
    lines : sequence of (n, 2) array_like, n >= 3
        Points in pixels, pixel centres at integer coordinates (OpenCV).  Written as a JSON list
        of lines of ``[x, y]``, one line per text line, floats at full (round-trip) precision.

    Raises
    ------
    ValueError
        Bad ``lines`` (not a non-empty sequence of (n >= 3, 2) finite arrays).
    CalibrationError
        The file cannot be written (naming it).
    """
    name = str(path)
    if isinstance(lines, np.ndarray) and lines.ndim == 3:
        lines = list(lines)
    if not isinstance(lines, (list, tuple)) or not lines:
        raise ValueError(f"expected a non-empty list of lines, got {_short(lines)}")
    rows = []
    for i, ln in enumerate(lines, start=1):
        try:
            a = np.asarray(ln, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"line {i}: expected an (n, 2) array of numbers, got {_short(ln)}") from None
        if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 3:
            raise ValueError(f"line {i}: expected an (n, 2) array with n >= 3, got shape {a.shape}")
        if not np.isfinite(a).all():
            j = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0]) + 1
            raise ValueError(f"line {i} point {j}: expected two finite numbers, got {a[j - 1].tolist()}")
        rows.append(json.dumps(a.tolist()))
    text = "[\n" + ",\n".join(rows) + "\n]\n"
    directory = os.path.dirname(os.path.abspath(name))
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=directory)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, name)
        tmp = None
    except OSError as exc:
        raise CalibrationError(f"{name}: expected a writable location, got {exc.strerror or exc}") from exc
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
