"""Camera calibration by Zhang's method (chessboard views), its JSON file, and a CLI.

The paper (its ref. [Zhang 2000]) calibrates the RealSense colour camera from chessboard views;
the intrinsics ``K`` and distortion ``(k1, k2, p1, p2, k3)`` then let the marker estimator turn
pixel corners into a metric pose. Usage::

  python -m regrasp_mjx.deploy.calibrate IMAGES... --board 9x6 --square-mm 25 --out camera.json

``--board`` counts inner corners (columns x rows), as ``cv2.findChessboardCorners`` does: a
9x6 board has 10x7 squares. ``k3`` is fixed at 0 unless ``--k3`` is given: with the dozen
views a calibration usually has, a free ``k3`` fits noise at the image corners.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import pathlib
import sys
from collections.abc import Sequence

import cv2
import numpy as np

from regrasp_mjx import cmdline
from regrasp_mjx.io import FileFormatError, atomic_write_json, parse_json

FORMAT = "regrasp_mjx.camera"
FORMAT_VERSION = 1
MIN_VIEWS = 5
MIN_SPREAD_DEG = 20.0
"""The least angle between the board's orientations in two views. Parallel boards leave the
focal length undetermined: six views facing the camera gave fx 12,434 px for 615 at an RMS of
0.025 px, six within +-5 degrees of one tilt axis 1.9% low, +-10 degrees 0.1% (synthetic 640x480
views, 2026-12-22), so the reprojection error alone cannot show a bad set."""
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
_DIST_LENGTHS = (4, 5, 8, 12, 14)  # the distortion models OpenCV knows


class CalibrationFileError(FileFormatError):
  """A camera calibration file is missing, not JSON, or holds bad values; the message names it."""


class CalibrationError(ValueError):
  """A set of views cannot calibrate a camera; the message says why."""


@dataclasses.dataclass(frozen=True)
class CameraCalibration:
  """Pinhole intrinsics and lens distortion of one camera at one resolution."""

  K: np.ndarray
  """Camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels, float64 ``[3, 3]``."""
  dist: np.ndarray
  """OpenCV distortion coefficients ``(k1, k2, p1, p2[, k3, ...])``, float64 ``[4|5|8|12|14]``."""
  image_size: tuple[int, int]
  """``(width, height)`` in pixels of the images the intrinsics belong to."""
  rms_px: float = float("nan")
  """RMS reprojection error of the calibration in pixels (NaN when not measured)."""

  def __post_init__(self):
    K = np.array(self.K, dtype=np.float64)
    dist = np.array(self.dist, dtype=np.float64).reshape(-1)
    if K.shape != (3, 3):
      raise ValueError(f"K must be 3x3, got shape {K.shape}")
    if dist.size not in _DIST_LENGTHS:
      raise ValueError(f"dist must have one of {_DIST_LENGTHS} coefficients, got {dist.size}")
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist))):
      raise ValueError("K and dist must be finite")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1 and K[1, 0] == K[2, 0] == K[2, 1] == 0):
      raise ValueError(f"K is not a camera matrix (fx, fy > 0, last row 0 0 1): {K.tolist()}")
    w, h = (int(v) for v in self.image_size)
    if w <= 0 or h <= 0 or (w, h) != tuple(self.image_size):
      raise ValueError(f"image_size must be two positive integers, got {self.image_size}")
    K.flags.writeable = False
    dist.flags.writeable = False
    object.__setattr__(self, "K", K)
    object.__setattr__(self, "dist", dist)
    object.__setattr__(self, "image_size", (w, h))
    object.__setattr__(self, "rms_px", float(self.rms_px))

  @property
  def fx(self) -> float:
    return float(self.K[0, 0])

  @property
  def fy(self) -> float:
    return float(self.K[1, 1])

  def to_json(self) -> dict:
    """The JSON object ``save`` writes."""
    return {
      "format": FORMAT,
      "format_version": FORMAT_VERSION,
      "K": self.K.tolist(),
      "dist": self.dist.tolist(),
      "image_size": list(self.image_size),
      "rms_px": None if math.isnan(self.rms_px) else self.rms_px,
    }

  def save(self, path: str | os.PathLike) -> pathlib.Path:
    """Writes the calibration as JSON, atomically."""
    return atomic_write_json(path, self.to_json())

  @classmethod
  def from_json(cls, obj, where: str = "camera calibration") -> CameraCalibration:
    """Builds a calibration from ``to_json``'s object; raises CalibrationFileError."""
    if not isinstance(obj, dict):
      raise CalibrationFileError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    if obj.get("format") != FORMAT:
      raise CalibrationFileError(f"{where}: format is {obj.get('format')!r}, expected {FORMAT!r}")
    if obj.get("format_version") != FORMAT_VERSION:
      raise CalibrationFileError(
        f"{where}: unknown format_version {obj.get('format_version')!r} "
        f"(this reader reads {FORMAT_VERSION})"
      )
    missing = [k for k in ("K", "dist", "image_size") if k not in obj]
    if missing:
      raise CalibrationFileError(f"{where}: missing {', '.join(missing)}")
    try:
      K = np.array(obj["K"], dtype=np.float64)
      dist = np.array(obj["dist"], dtype=np.float64)
      size = obj["image_size"]
      if not (isinstance(size, list) and len(size) == 2 and all(type(v) is int for v in size)):
        raise ValueError(f"image_size must be [width, height] integers, got {size!r}")
      if dist.ndim != 1:
        raise ValueError(f"dist must be a flat list, got shape {dist.shape}")
      rms = obj.get("rms_px")
      rms = float("nan") if rms is None else float(rms)
      return cls(K, dist, (size[0], size[1]), rms)
    except (TypeError, ValueError, OverflowError) as e:  # Overflow: an int too big for a float
      raise CalibrationFileError(f"{where}: {e}") from e

  @classmethod
  def load(cls, path: str | os.PathLike) -> CameraCalibration:
    """Reads ``save``'s file; raises CalibrationFileError naming the file and the problem."""
    path = pathlib.Path(path)
    where = f"camera calibration {path}"
    try:
      text = path.read_text()
    except FileNotFoundError as e:
      raise CalibrationFileError(f"{where}: no such file") from e
    except (OSError, UnicodeDecodeError) as e:
      raise CalibrationFileError(f"{where}: unreadable ({type(e).__name__}: {e})") from e
    return cls.from_json(parse_json(text, where, CalibrationFileError), where)


@dataclasses.dataclass(frozen=True)
class CalibrationResult:
  """A calibration and what went into it."""

  calibration: CameraCalibration
  used: list[str]
  """Names of the views whose board was found and used."""
  skipped: list[str]
  """Names of the views without a (complete) board."""
  per_view_rms_px: list[float]
  """RMS reprojection error of each used view, in pixels."""


def board_points(board: tuple[int, int], square_mm: float) -> np.ndarray:
  """Inner-corner positions ``[cols*rows, 3]`` (mm, z = 0) in findChessboardCorners' order."""
  cols, rows = board
  grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)  # x varies fastest, like the detector
  return np.hstack([grid * square_mm, np.zeros((len(grid), 1))]).astype(np.float32)


def find_board(image: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
  """Sub-pixel inner corners ``[cols*rows, 2]`` of a chessboard, or None when not all are found."""
  gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
  flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
  found, corners = cv2.findChessboardCorners(gray, board, flags=flags)
  if not found:
    return None
  # The window is capped by the square size in pixels: a window wider than a square pulls the
  # corner toward the neighbouring one.
  side = np.min(np.linalg.norm(np.diff(corners.reshape(-1, 2)[: board[0]], axis=0), axis=1))
  win = int(max(2, min(11, side // 3)))
  criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
  corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), criteria)
  return corners.reshape(-1, 2)


def calibrate_from_corners(
  views: Sequence[np.ndarray],
  board: tuple[int, int],
  square_mm: float,
  image_size: tuple[int, int],
  *,
  fix_k3: bool = True,
  min_views: int = MIN_VIEWS,
) -> tuple[CameraCalibration, list[float]]:
  """Zhang's method on detected corners; returns the calibration and per-view RMS (px)."""
  _check_min_views(min_views)
  if len(views) < min_views:
    raise CalibrationError(
      f"only {len(views)} usable view(s) with a complete {board[0]}x{board[1]} board; "
      f"need at least {min_views}"
    )
  obj = board_points(board, square_mm)
  obj_pts = [obj] * len(views)
  img_pts = [np.asarray(v, dtype=np.float32).reshape(-1, 1, 2) for v in views]
  flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
  criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-12)
  try:
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
      obj_pts, img_pts, image_size, None, None, flags=flags, criteria=criteria
    )
  except cv2.error as e:
    raise CalibrationError(f"cv2.calibrateCamera failed: {e.err or e}") from e
  if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist)) and math.isfinite(rms)):
    raise CalibrationError("calibration diverged (non-finite intrinsics); add more varied views")
  spread = orientation_spread_deg(rvecs)
  if spread < MIN_SPREAD_DEG:
    raise CalibrationError(
      f"the board's orientations differ by at most {spread:.1f} degrees between views, need "
      f"{MIN_SPREAD_DEG:g}: tilt it 20-45 degrees between views (parallel boards leave the focal "
      f"length undetermined: fx came out {K[0, 0]:.0f} px)"
    )
  per_view = []
  for o, p, r, t in zip(obj_pts, img_pts, rvecs, tvecs, strict=True):
    proj, _ = cv2.projectPoints(o, r, t, K, dist)
    per_view.append(float(np.sqrt(np.mean(np.sum((proj - p) ** 2, axis=-1)))))
  return CameraCalibration(K, dist.reshape(-1)[:5], image_size, rms), per_view


def _check_min_views(min_views: int) -> None:
  if min_views < 3:
    raise CalibrationError(
      f"min_views must be >= 3 (Zhang's method needs three views), got {min_views}"
    )


def orientation_spread_deg(rvecs) -> float:
  """The largest angle between the board's normals in any two views (degrees)."""
  normals = np.array([cv2.Rodrigues(np.asarray(r, np.float64))[0][:, 2] for r in rvecs])
  cos = np.clip(normals @ normals.T, -1.0, 1.0)
  return float(np.degrees(np.arccos(cos.min())))


def list_images(paths: Sequence[str | os.PathLike]) -> list[pathlib.Path]:
  """Expands directories to their sorted image files; files are kept in the order given."""
  out = []
  for p in map(pathlib.Path, paths):
    if p.is_dir():
      found = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
      if not found:
        raise CalibrationError(f"{p}: directory holds no images ({', '.join(IMAGE_SUFFIXES)})")
      out.extend(found)
    elif p.exists():
      out.append(p)
    else:
      raise CalibrationError(f"{p}: no such file")
  if not out:
    raise CalibrationError("no images given")
  return out


def calibrate_images(
  paths: Sequence[str | os.PathLike],
  board: tuple[int, int],
  square_mm: float,
  *,
  fix_k3: bool = True,
  min_views: int = MIN_VIEWS,
) -> CalibrationResult:
  """Reads image files (or folders of them), finds the board in each, and calibrates."""
  if square_mm <= 0 or not math.isfinite(square_mm):
    raise CalibrationError(f"square size must be a positive number of mm, got {square_mm}")
  _check_min_views(min_views)
  files = list_images(paths)
  size = None
  views, used, skipped = [], [], []
  for f in files:
    img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
    if img is None:
      raise CalibrationError(f"{f}: unreadable image (not an image format OpenCV reads)")
    this_size = (img.shape[1], img.shape[0])
    if size is None:
      size = this_size
    elif this_size != size:
      raise CalibrationError(
        f"{f}: image is {this_size[0]}x{this_size[1]} but {files[0]} is {size[0]}x{size[1]}; "
        "all views must come from one camera resolution"
      )
    corners = find_board(img, board)
    if corners is None:
      skipped.append(str(f))
    else:
      views.append(corners)
      used.append(str(f))
  if not views:
    raise CalibrationError(
      f"no {board[0]}x{board[1]} chessboard (inner corners) found in any of {len(files)} image(s); "
      "check --board"
    )
  calib, per_view = calibrate_from_corners(
    views, board, square_mm, size, fix_k3=fix_k3, min_views=min_views
  )
  return CalibrationResult(calib, used, skipped, per_view)


def parse_board(text: str) -> tuple[int, int]:
  """``"9x6"`` -> ``(9, 6)`` inner corners (columns, rows)."""
  parts = text.lower().split("x")
  try:
    cols, rows = (int(p) for p in parts)
  except ValueError:
    raise ValueError(f"--board must look like 9x6 (inner corners), got {text!r}") from None
  if cols < 2 or rows < 2:
    raise ValueError(f"--board needs at least 2x2 inner corners, got {text!r}")
  return cols, rows


class _Parser(argparse.ArgumentParser):
  def error(self, message):  # one line, no usage block: the CLI contract is "error: ..."
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; returns the exit status (0 ok, 2 bad input)."""
  ap = _Parser(
    prog="python -m regrasp_mjx.deploy.calibrate",
    description="Calibrate a camera from chessboard images (Zhang's method).",
  )
  ap.add_argument("images", nargs="+", help="image files or folders of images")
  ap.add_argument("--board", default="9x6", help="inner corners, columns x rows (default 9x6)")
  ap.add_argument("--square-mm", type=float, default=25.0, help="square side in mm (default 25)")
  ap.add_argument("--out", default="camera.json", help="output JSON (default camera.json)")
  ap.add_argument("--min-views", type=int, default=MIN_VIEWS, help="fewest usable views")
  ap.add_argument("--k3", action="store_true", help="also estimate k3 (fixed at 0 by default)")
  args = ap.parse_args(argv)
  try:
    board = parse_board(args.board)
    cmdline.check_output(args.out, "--out", "a calibration .json")  # before the work
    res = calibrate_images(
      args.images, board, args.square_mm, fix_k3=not args.k3, min_views=args.min_views
    )
    res.calibration.save(args.out)
  except (ValueError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  c = res.calibration
  print(f"views used: {len(res.used)}, skipped (board not found): {len(res.skipped)}")
  for s in res.skipped:
    print(f"  skipped {s}")
  print(f"RMS reprojection error: {c.rms_px:.4f} px")
  print(f"fx={c.K[0, 0]:.3f} fy={c.K[1, 1]:.3f} cx={c.K[0, 2]:.3f} cy={c.K[1, 2]:.3f} px")
  print("dist (k1 k2 p1 p2 k3): " + " ".join(f"{d:.6f}" for d in c.dist))
  print(f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
