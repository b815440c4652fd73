"""A synthetic camera: flat textured plates (markers, chessboards, the palm) at known poses.

It exists so the marker estimator and the calibration can be tested against ground truth
without a robot. Conventions:

- Lengths are in **millimetres**; poses are 4x4 homogeneous ``T_a_b`` mapping points in frame
  ``b`` to frame ``a`` (so ``T_cam_marker`` places a marker in the camera frame).
- Camera frame: OpenCV's (x right, y down, z along the optical axis).
- A plate's frame: origin at its centre, x to the right of its texture, y to the texture's top,
  z out of the printed face. This is the ArUco convention (``SOLVEPNP_IPPE_SQUARE`` corners
  ``(-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2)`` are the texture's top-left, top-right,
  bottom-right, bottom-left).
- A rectangular marker plate (the paper's is 87 x 62 mm) carries a *square* pattern of side
  ``size_mm`` centred on a white plate of ``plate_mm``; the white margin is the quiet zone the
  detectors need. ``HandScene`` defaults to the 87 x 62 mm plate with a 50 mm pattern
  (``PAPER_PLATE_MM``, ``PAPER_PATTERN_MM``).

Image formation, per frame: each plate's texture is warped (a plane-to-image homography) into
an ideal pinhole canvas ``supersample`` times finer than the output, in list order (later plates
cover earlier ones, which is right for things stacked on the palm and seen from above); the
canvas is resampled through the lens distortion (for every output sub-pixel, its undistorted
ray from ``cv2.undistortPoints``) and box-filtered down to the output pixels, which integrates
each pixel's area like a sensor does. Then lighting (black and white levels, a linear
illumination gradient), Gaussian optical blur, optional linear motion blur, Gaussian noise from
a seeded ``numpy.random.Generator``, and 8-bit quantization. Equal inputs and seeds give equal
frames.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence

import cv2
import numpy as np

from regrasp_mjx.deploy.calibrate import CameraCalibration, board_points

ARUCO_DICT = cv2.aruco.DICT_4X4_50
PAPER_PLATE_MM = (87.0, 62.0)
"""The paper's marker plate, width x height in mm (its Fig. 7)."""
PAPER_PATTERN_MM = 50.0
"""Side of the square pattern printed on the paper-sized plate (6 mm white margin top/bottom)."""


def realsense_like_camera(
  width: int = 640, height: int = 480, dist: Sequence[float] = (0.08, -0.15, 0.0005, -0.0003, 0.0)
) -> CameraCalibration:
  """A RealSense-D4xx-like colour camera: 615 px focal length at 640 x 480 (55 x 43 degrees field
  of view), principal point a few pixels off centre, mild distortion."""
  f = 615.0 * width / 640.0
  K = np.array([[f, 0, width / 2 - 0.5 + 3.2], [0, f, height / 2 - 0.5 - 2.1], [0, 0, 1]])
  return CameraCalibration(K, np.asarray(dist, dtype=np.float64), (width, height))


# ---------------------------------------------------------------------------------------------
# Poses.


def rot_x(deg: float) -> np.ndarray:
  """3x3 rotation about x by ``deg`` degrees."""
  c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
  return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(deg: float) -> np.ndarray:
  """3x3 rotation about y by ``deg`` degrees."""
  c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
  return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(deg: float) -> np.ndarray:
  """3x3 rotation about z by ``deg`` degrees."""
  c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def make_T(R: np.ndarray | None = None, t: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
  """4x4 transform from a rotation (identity if None) and a translation in mm."""
  T = np.eye(4)
  if R is not None:
    T[:3, :3] = R
  T[:3, 3] = t
  return T


def invert_T(T: np.ndarray) -> np.ndarray:
  """Inverse of a rigid 4x4 transform."""
  Ti = np.eye(4)
  Ti[:3, :3] = T[:3, :3].T
  Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
  return Ti


def look_at(eye_mm: Sequence[float], target_mm: Sequence[float], up: Sequence[float]) -> np.ndarray:
  """``T_world_cam`` of a camera at ``eye`` whose optical axis passes through ``target``.

  The image's "up" (-y of the camera) is as close to ``up`` as the axis allows.
  """
  eye, target = np.asarray(eye_mm, float), np.asarray(target_mm, float)
  z = target - eye
  z /= np.linalg.norm(z)
  y = -(np.asarray(up, float) - np.dot(up, z) * z)
  if np.linalg.norm(y) < 1e-9:
    raise ValueError("look_at: 'up' is parallel to the optical axis")
  y /= np.linalg.norm(y)
  x = np.cross(y, z)
  return make_T(np.column_stack([x, y, z]), eye)


# ---------------------------------------------------------------------------------------------
# Plates and textures.


@dataclasses.dataclass(frozen=True, eq=False)
class Plate:
  """A flat rectangle in the scene, textured or uniform."""

  T_cam_plate: np.ndarray
  """Pose of the plate's centre frame in the camera frame (4x4, mm)."""
  width_mm: float
  """Extent along the plate's x."""
  height_mm: float
  """Extent along the plate's y."""
  texture: np.ndarray | None = None
  """uint8 greyscale image covering the whole plate (row 0 at +y), or None for a uniform plate."""
  reflectance: float = 1.0
  """Reflectance in [0, 1] of a uniform plate; a texture's 255 means reflectance 1."""


def aruco_pattern(
  marker_id: int, dictionary: int = ARUCO_DICT, px_per_module: int = 64
) -> np.ndarray:
  """The square pattern (black border included) of an ArUco marker as uint8."""
  d = cv2.aruco.getPredefinedDictionary(dictionary)
  if not 0 <= marker_id < d.bytesList.shape[0]:
    raise ValueError(
      f"ArUco id {marker_id} is outside the dictionary (0..{d.bytesList.shape[0] - 1})"
    )
  modules = d.markerSize + 2
  return cv2.aruco.generateImageMarker(d, marker_id, modules * px_per_module)


def qr_pattern(payload: str, px_per_module: int = 32) -> np.ndarray:
  """A QR code (modules only; the encoder's quiet zone is cut off) as uint8."""
  img = cv2.QRCodeEncoder.create().encode(payload)
  # The encoder leaves a white quiet zone; cut to the first and last dark rows and columns.
  dark = np.argwhere(img < 128)
  (r0, c0), (r1, c1) = dark.min(axis=0), dark.max(axis=0)
  code = img[r0 : r1 + 1, c0 : c1 + 1]
  return cv2.resize(code, None, fx=px_per_module, fy=px_per_module, interpolation=cv2.INTER_NEAREST)


def _mount(pattern: np.ndarray, size_mm: float, plate_mm: tuple[float, float]) -> tuple:
  """Centres a square pattern on a white plate; returns (texture, plate width, plate height)."""
  if plate_mm[0] < size_mm or plate_mm[1] < size_mm:
    raise ValueError(f"plate {plate_mm} mm is smaller than its {size_mm} mm pattern")
  px_per_mm = pattern.shape[0] / size_mm
  # Whole texels of margin on each side keep the pattern exactly centred and exactly size_mm.
  mx = round((plate_mm[0] - size_mm) / 2 * px_per_mm)
  my = round((plate_mm[1] - size_mm) / 2 * px_per_mm)
  tex = cv2.copyMakeBorder(pattern, my, my, mx, mx, cv2.BORDER_CONSTANT, value=255)
  return tex, tex.shape[1] / px_per_mm, tex.shape[0] / px_per_mm


def marker_plate(
  T_cam_marker: np.ndarray,
  size_mm: float,
  *,
  kind: str = "aruco",
  marker_id: int = 0,
  payload: str = "regrasp",
  plate_mm: tuple[float, float] | None = None,
  dictionary: int = ARUCO_DICT,
) -> Plate:
  """An ArUco marker or a QR code of side ``size_mm`` on a white plate (default margin 1/6 side)."""
  if plate_mm is None:
    plate_mm = (size_mm * 4 / 3, size_mm * 4 / 3)
  tex, w, h = _marker_texture(kind, marker_id, payload, float(size_mm), tuple(plate_mm), dictionary)
  return Plate(np.asarray(T_cam_marker, float), w, h, tex)


@functools.lru_cache(maxsize=16)
def _marker_texture(
  kind: str, marker_id: int, payload: str, size_mm: float, plate_mm: tuple, dictionary: int
) -> tuple[np.ndarray, float, float]:
  """The mounted pattern, read-only and made once: a scene places the same marker at every
  frame and at every instant of an exposure."""
  if kind == "aruco":
    pattern = aruco_pattern(marker_id, dictionary)
  elif kind == "qr":
    pattern = qr_pattern(payload)
  else:
    raise ValueError(f"marker kind must be 'aruco' or 'qr', got {kind!r}")
  tex, w, h = _mount(pattern, size_mm, plate_mm)
  tex.flags.writeable = False
  return tex, w, h


def chessboard_texture(
  board: tuple[int, int], margin_squares: float = 1.0, px: int = 32
) -> np.ndarray:
  """A chessboard with ``board`` inner corners (columns, rows) and a white margin, as uint8."""
  cols, rows = board[0] + 1, board[1] + 1
  sq = np.indices((rows, cols)).sum(axis=0) % 2
  img = np.where(sq == 0, 0, 255).astype(np.uint8)
  img = np.kron(img, np.ones((px, px), np.uint8))
  m = round(margin_squares * px)
  return cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=255)


def chessboard_plate(
  T_cam_board: np.ndarray, board: tuple[int, int], square_mm: float, margin_squares: float = 1.0
) -> Plate:
  """A chessboard plate. ``T_cam_board`` places the *first inner corner* frame of
  ``calibrate.board_points`` (x along the columns, y along the rows, z into the board), so the
  board points map to the camera with ``T_cam_board``.
  """
  tex = chessboard_texture(board, margin_squares)
  w = (board[0] + 1 + 2 * margin_squares) * square_mm
  h = (board[1] + 1 + 2 * margin_squares) * square_mm
  # Board frame (image-like: y down the rows, z into the board) -> plate frame (y up, z out).
  centre = np.array([(board[0] - 1) / 2 * square_mm, (board[1] - 1) / 2 * square_mm, 0.0])
  T_board_plate = make_T(np.diag([1.0, -1.0, -1.0]), centre)
  return Plate(np.asarray(T_cam_board, float) @ T_board_plate, w, h, tex)


# ---------------------------------------------------------------------------------------------
# Rendering.


@dataclasses.dataclass(frozen=True, kw_only=True)
class Imaging:
  """Lighting, optics and sensor noise of a synthetic frame."""

  black: float = 20.0
  """Grey level of a reflectance-0 surface."""
  white: float = 215.0
  """Grey level of a reflectance-1 surface."""
  gradient: tuple[float, float] = (0.0, 0.0)
  """Relative illumination change from the left to the right and the top to the bottom edge."""
  background: float = 0.25
  """Reflectance where no plate is seen."""
  blur_sigma_px: float = 0.9
  """Gaussian optical blur (pixels); 0 turns it off."""
  motion_blur_px: float = 0.0
  """Length of a linear motion-blur kernel (pixels); 0 turns it off."""
  motion_blur_angle_deg: float = 0.0
  """Direction of the motion blur in the image (0 = along +x)."""
  noise_sigma: float = 2.5
  """Standard deviation of additive Gaussian pixel noise (grey levels)."""
  supersample: int = 3
  """Sub-samples per pixel along each axis (anti-aliasing and pixel-area integration)."""
  bgr: bool = False
  """Return a 3-channel BGR frame instead of greyscale."""


@functools.lru_cache(maxsize=8)
def _distortion_map(K_key: tuple, dist_key: tuple, size: tuple[int, int], ss: int):
  """Canvas coordinates of every output sub-pixel; returns (map_x, map_y, canvas origin, shape)."""
  K = np.array(K_key).reshape(3, 3)
  dist = np.array(dist_key)
  w, h = size
  i = (np.arange(w * ss, dtype=np.float64) - (ss - 1) / 2) / ss
  j = (np.arange(h * ss, dtype=np.float64) - (ss - 1) / 2) / ss
  u, v = np.meshgrid(i, j)
  pts = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
  if np.any(dist != 0):
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    ideal = cv2.undistortPoints(pts, K, dist, P=K, criteria=crit).reshape(h * ss, w * ss, 2)
  else:
    ideal = pts.reshape(h * ss, w * ss, 2)
  lo = np.floor(ideal.reshape(-1, 2).min(axis=0)) - 2
  hi = np.ceil(ideal.reshape(-1, 2).max(axis=0)) + 2
  shape = (int(hi[1] - lo[1]) * ss, int(hi[0] - lo[0]) * ss)
  if shape[0] * shape[1] > 6 * (w * ss) * (h * ss):
    raise ValueError(f"distortion {dist.tolist()} is too strong to render (canvas {shape})")
  cx = (ss * (ideal[..., 0] - lo[0]) + (ss - 1) / 2).astype(np.float32)
  cy = (ss * (ideal[..., 1] - lo[1]) + (ss - 1) / 2).astype(np.float32)
  mx, my = cv2.convertMaps(cx, cy, cv2.CV_16SC2)
  return mx, my, lo, shape


def _plate_texture(plate: Plate, scale: float) -> tuple[np.ndarray, float, float]:
  """Texture prefiltered to about one texel per canvas pixel; returns (texture, texels/mm x, y)."""
  tex = plate.texture
  texels_per_px = tex.shape[1] / plate.width_mm / scale
  level = max(0, int(math.floor(math.log2(max(texels_per_px, 1.0)))))
  if level > 0:
    # Minifying a sharp texture by more than 2x in warpPerspective would alias; prefilter it.
    # An explicit size, so the texture's extent maps exactly onto the plate (with fx=fy=f,
    # OpenCV scales by f exactly and crops the remainder, shifting the pattern).
    f = 0.5**level
    size = (max(1, round(tex.shape[1] * f)), max(1, round(tex.shape[0] * f)))
    tex = cv2.resize(tex, size, interpolation=cv2.INTER_AREA)
  return tex, tex.shape[1] / plate.width_mm, tex.shape[0] / plate.height_mm


def project_points(
  camera: CameraCalibration, T_cam_obj: np.ndarray, points_mm: np.ndarray
) -> np.ndarray:
  """Pixel positions ``[N, 2]`` (with distortion) of points ``[N, 3]`` given in frame ``obj``."""
  rvec, _ = cv2.Rodrigues(np.ascontiguousarray(T_cam_obj[:3, :3]))
  px, _ = cv2.projectPoints(
    np.asarray(points_mm, np.float64).reshape(-1, 1, 3),
    rvec,
    T_cam_obj[:3, 3],
    camera.K,
    camera.dist,
  )
  return px.reshape(-1, 2)


def plate_corners(plate: Plate) -> np.ndarray:
  """The plate's corners ``[4, 3]`` in its frame: top-left, top-right, bottom-right, bottom-left."""
  w, h = plate.width_mm / 2, plate.height_mm / 2
  return np.array([[-w, h, 0], [w, h, 0], [w, -h, 0], [-w, -h, 0]])


def render(
  camera: CameraCalibration,
  plates: Sequence[Plate],
  imaging: Imaging = Imaging(),
  rng: np.random.Generator | None = None,
) -> np.ndarray:
  """Renders ``plates`` (later ones on top) as a uint8 frame ``[H, W]`` (or ``[H, W, 3]`` BGR).

  ``rng`` draws the pixel noise; None means a Generator seeded with 0.
  """
  return render_exposure(camera, [plates], imaging, rng)


def render_exposure(
  camera: CameraCalibration,
  plate_sets: Sequence[Sequence[Plate]],
  imaging: Imaging = Imaging(),
  rng: np.random.Generator | None = None,
  row_weights: np.ndarray | None = None,
) -> np.ndarray:
  """One frame exposed over the scenes ``plate_sets`` (the instants of the shutter's opening).

  The sensor integrates light, so the reflectance images are averaged before lighting, optics,
  noise and quantization: a moving edge smears over the distance it travels in the exposure
  (motion blur), while what stays still stays sharp. One set is an instantaneous exposure, the
  same frame as ``render``.

  ``row_weights`` ``[H, N]`` (N = len(plate_sets), each row summing to 1) weighs the instants
  per image row instead of the plain mean: a rolling shutter, whose rows are exposed one after
  another (``shutter_weights``).
  """
  if not plate_sets:
    raise ValueError("an exposure needs at least one scene (plate set), got none")
  rng = np.random.default_rng(0) if rng is None else rng
  n = len(plate_sets)
  if row_weights is not None:
    row_weights = np.asarray(row_weights, np.float32)
    shape = (camera.image_size[1], n)
    if row_weights.shape != shape:
      raise ValueError(
        f"row_weights must have shape {shape} (rows, instants), got {row_weights.shape}"
      )
  refl = _reflectance(camera, plate_sets[0], imaging)
  # Only what moves changes between the instants: outside the moving plates' window every
  # instant is the first, so the mean is taken inside it (the same frame, a fraction of the
  # work: the remap of the whole canvas is most of a frame's cost).
  x0, y0, x1, y1 = window = _moving_window(camera, plate_sets) if n > 1 else (0, 0, 0, 0)
  if x1 <= x0 or y1 <= y0:  # one instant, or nothing moved
    return finish(refl, imaging, rng)
  if row_weights is None:
    acc = refl[y0:y1, x0:x1].copy()
    for plates in plate_sets[1:]:
      acc += _reflectance(camera, plates, imaging, window)
    refl[y0:y1, x0:x1] = acc * (1.0 / n)
  else:
    w = row_weights[y0:y1]
    acc = refl[y0:y1, x0:x1] * w[:, :1]
    for i in range(1, n):
      # An instant counts only in the rows that were open at it: only they are rendered.
      rows = np.flatnonzero(w[:, i])
      if rows.size:
        r0, r1 = int(rows[0]), int(rows[-1]) + 1
        part = _reflectance(camera, plate_sets[i], imaging, (x0, y0 + r0, x1, y0 + r1))
        acc[r0:r1] += part * w[r0:r1, i : i + 1]
    refl[y0:y1, x0:x1] = acc
  return finish(refl, imaging, rng)


def shutter_weights(times: np.ndarray, row_starts: np.ndarray, exposure_s: float) -> np.ndarray:
  """Weights ``[R, N]`` of the instants ``times`` (``[N]``, evenly spaced, rising) for rows
  whose shutter opens at ``row_starts`` (``[R]``) for ``exposure_s``: the mean, over each row's
  opening, of the scene interpolated linearly in time between the instants (the value at the
  opening for ``exposure_s`` 0). Openings must lie within ``times[0]`` to ``times[-1]``; each
  row sums to 1."""
  t = np.asarray(times, float)
  a = np.asarray(row_starts, float)[:, None]
  if t.size == 1:
    return np.ones((a.shape[0], 1))
  h = (t[-1] - t[0]) / (t.size - 1)
  if exposure_s <= 0:
    w = np.maximum(0.0, 1.0 - np.abs(a - t) / h)
  else:

    def cdf(x):  # the integral of each instant's hat function up to x, in units of h
      u = np.clip((x - t) / h, -1.0, 1.0)
      return np.where(u <= 0, (u + 1) ** 2 / 2, 1 - (1 - u) ** 2 / 2)

    w = (cdf(a + exposure_s) - cdf(a)) * (h / exposure_s)
  return w / w.sum(axis=1, keepdims=True)


def _same_plate(a: Plate, b: Plate) -> bool:
  if a is b:
    return True
  if (a.width_mm, a.height_mm, a.reflectance) != (b.width_mm, b.height_mm, b.reflectance):
    return False
  if not np.array_equal(a.T_cam_plate, b.T_cam_plate):
    return False
  if a.texture is None or b.texture is None:
    return a.texture is b.texture
  return a.texture is b.texture or np.array_equal(a.texture, b.texture)


def _moving_window(
  camera: CameraCalibration, plate_sets: Sequence[Sequence[Plate]]
) -> tuple[int, int, int, int]:
  """Output pixels ``(x0, y0, x1, y1)`` holding every plate that differs between the sets, at
  every instant (projected corners, with distortion, plus a margin); the whole frame when the
  sets differ in their number of plates."""
  w, h = camera.image_size
  first = plate_sets[0]
  if any(len(p) != len(first) for p in plate_sets):
    return 0, 0, w, h
  moving = [
    i for i in range(len(first)) if not all(_same_plate(first[i], p[i]) for p in plate_sets)
  ]
  if not moving:
    return 0, 0, 0, 0
  pts = np.concatenate(
    [
      project_points(camera, np.asarray(p[i].T_cam_plate, float), plate_corners(p[i]))
      for p in plate_sets
      for i in moving
    ]
  )
  if not np.isfinite(pts).all():
    return 0, 0, w, h
  # 4 px: the bilinear taps and a distorted edge's bulge between its corners (a few tenths of
  # a pixel on these cameras).
  lo = np.floor(pts.min(axis=0)).astype(int) - 4
  hi = np.ceil(pts.max(axis=0)).astype(int) + 5
  return max(lo[0], 0), max(lo[1], 0), min(hi[0], w), min(hi[1], h)


def _reflectance(
  camera: CameraCalibration,
  plates: Sequence[Plate],
  imaging: Imaging,
  window: tuple[int, int, int, int] | None = None,
) -> np.ndarray:
  """The scene's reflectance seen through ``camera``, float32 ``[H, W]`` in [0, 1]; with
  ``window`` (output pixels ``x0, y0, x1, y1``), only that part of it."""
  ss = int(imaging.supersample)
  if ss < 1:
    raise ValueError(f"supersample must be >= 1, got {ss}")
  K = camera.K
  mx, my, lo, shape = _distortion_map(
    tuple(K.ravel()), tuple(camera.dist.ravel()), camera.image_size, ss
  )
  # Ideal pixel p -> canvas c = ss * (p - lo) + (ss - 1) / 2.
  C = np.array([[ss, 0, (ss - 1) / 2 - ss * lo[0]], [0, ss, (ss - 1) / 2 - ss * lo[1]], [0, 0, 1]])
  canvas = np.full(shape, round(255 * imaging.background), np.uint8)
  for plate in plates:
    T = np.asarray(plate.T_cam_plate, float)
    corners_cam = plate_corners(plate) @ T[:3, :3].T + T[:3, 3]
    if np.any(corners_cam[:, 2] <= 1.0):
      raise ValueError("a plate reaches behind the camera; only plates fully in front render")
    c = corners_cam @ (C @ K).T
    c = c[:, :2] / c[:, 2:]
    x0, y0 = np.floor(c.min(axis=0)).astype(int) - 2
    x1, y1 = np.ceil(c.max(axis=0)).astype(int) + 3
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, shape[1]), min(y1, shape[0])
    if x1 <= x0 or y1 <= y0:
      continue
    # The plate's outline is filled exactly (1/256 px) and the texture is sampled inside it,
    # so plate edges are neither shrunk nor grown by the interpolation's border handling.
    poly = np.rint((c - [x0, y0]) * 256).astype(np.int32)
    roi = canvas[y0:y1, x0:x1]
    if plate.texture is None:
      cv2.fillConvexPoly(
        roi, poly, round(255 * float(np.clip(plate.reflectance, 0, 1))), cv2.LINE_8, 8
      )
      continue
    # Canvas pixels per mm on the plate, from the shortest projected edge: picks the mip level.
    edges = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    scale = min(edges[0] / plate.width_mm, edges[1] / plate.height_mm)
    tex, tx, ty = _plate_texture(plate, max(scale, 1e-6))
    # Texel (u, v) (centres at integers) -> plate mm (x right, y up).
    A = np.array(
      [
        [1 / tx, 0, 0.5 / tx - plate.width_mm / 2],
        [0, -1 / ty, plate.height_mm / 2 - 0.5 / ty],
        [0, 0, 1],
      ]
    )
    H = (
      np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]])
      @ C
      @ K
      @ np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]])
      @ A
    )
    warped = cv2.warpPerspective(
      tex, H, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    mask = np.zeros_like(warped)
    cv2.fillConvexPoly(mask, poly, 255, cv2.LINE_8, 8)
    np.copyto(roi, warped, where=mask > 0)
  w, h = camera.image_size
  if window is not None:
    x0, y0, x1, y1 = window
    w, h = x1 - x0, y1 - y0
    mx, my = mx[y0 * ss : y1 * ss, x0 * ss : x1 * ss], my[y0 * ss : y1 * ss, x0 * ss : x1 * ss]
  fine = cv2.remap(canvas, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
  return cv2.resize(fine.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) / 255.0


def finish(reflectance: np.ndarray, imaging: Imaging, rng: np.random.Generator) -> np.ndarray:
  """Lighting, blur, noise and quantization of a reflectance image ``[H, W]`` in [0, 1]."""
  h, w = reflectance.shape
  img = imaging.black + (imaging.white - imaging.black) * reflectance.astype(np.float32)
  gx, gy = imaging.gradient
  if gx or gy:
    ramp_x = np.linspace(-0.5, 0.5, w, dtype=np.float32) * gx
    ramp_y = np.linspace(-0.5, 0.5, h, dtype=np.float32)[:, None] * gy
    img *= 1.0 + ramp_x + ramp_y
  if imaging.blur_sigma_px > 0:
    img = cv2.GaussianBlur(img, (0, 0), imaging.blur_sigma_px)
  if imaging.motion_blur_px > 0:
    img = cv2.filter2D(
      img, -1, _motion_kernel(imaging.motion_blur_px, imaging.motion_blur_angle_deg)
    )
  if imaging.noise_sigma > 0:
    img += rng.normal(0.0, imaging.noise_sigma, img.shape).astype(np.float32)
  out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
  return cv2.cvtColor(out, cv2.COLOR_GRAY2BGR) if imaging.bgr else out


def _motion_kernel(length_px: float, angle_deg: float) -> np.ndarray:
  n = int(math.ceil(length_px)) | 1
  k = np.zeros((n, n), np.float32)
  c = (n - 1) / 2
  dx, dy = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
  p0 = (round((c - dx * length_px / 2) * 16), round((c - dy * length_px / 2) * 16))
  p1 = (round((c + dx * length_px / 2) * 16), round((c + dy * length_px / 2) * 16))
  cv2.line(k, p0, p1, 1.0, 1, cv2.LINE_AA, shift=4)
  return k / k.sum()


# ---------------------------------------------------------------------------------------------
# The re-grasp hand scene.


@dataclasses.dataclass(frozen=True, kw_only=True)
class HandScene:
  """A camera looking at the palm, and what lies on it.

  Palm frame: origin at the palm centre, y along the rail, z the palm normal (out of the palm),
  x = y cross z. The object slides along the rail; its reference point is on the rail at
  ``(0, object_y_mm, 0)``. The object marker lies face-up on top of the object, its axes
  aligned with the palm's (texture top toward +y).
  """

  distance_mm: float = 400.0
  """Camera centre to ``look_at_mm``."""
  tilt_deg: float = 30.0
  """Angle between the optical axis and the palm normal (0 = looking straight at the palm)."""
  azimuth_deg: float = 0.0
  """Direction of the tilt about the palm normal: 0 puts the camera on the -y side (looking
  up the rail), 90 on the +x side."""
  roll_deg: float = 0.0
  """Rotation of the camera about its optical axis."""
  look_at_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
  """Palm-frame point the optical axis passes through."""
  palm_mm: tuple[float, float] = (170.0, 240.0)
  """Palm plate extent along x and y (a uniform plate at z = 0)."""
  palm_reflectance: float = 0.3
  object_size_mm: tuple[float, float, float] = (40.0, 180.0, 30.0)
  """The object box along x, y, z (the training cuboid); its bottom face rests on the palm."""
  object_reflectance: float = 0.55
  marker_kind: str = "aruco"
  marker_id: int = 7
  marker_payload: str = "regrasp-object"
  marker_size_mm: float = PAPER_PATTERN_MM
  plate_mm: tuple[float, float] = PAPER_PLATE_MM
  marker_offset_mm: tuple[float, float, float] = (0.0, 55.0, 30.0)
  """Centre of the marker pattern relative to the object's reference point (palm axes): near
  the object's end (as in the paper), on its top face (z = object height)."""
  reference_marker_id: int | None = None
  """ArUco id of a marker fixed on the palm, or None for none."""
  reference_size_mm: float = 40.0
  reference_T_palm_marker: tuple = ((1, 0, 0, 55.0), (0, 1, 0, -70.0), (0, 0, 1, 0.0), (0, 0, 0, 1))
  """Pose of the reference marker's pattern centre in the palm frame (beside the rail)."""

  def T_palm_cam(self) -> np.ndarray:
    """Camera pose in the palm frame."""
    target = np.asarray(self.look_at_mm, float)
    d = rot_z(self.azimuth_deg) @ rot_x(self.tilt_deg) @ np.array([0.0, 0.0, 1.0])
    # rot_x(+tilt) turns +z toward -y, so azimuth 0 puts the camera on the -y side.
    eye = target + self.distance_mm * d
    up = rot_z(self.azimuth_deg) @ np.array([0.0, 1.0, 0.0])
    T = look_at(eye, target, up)
    return T @ make_T(rot_z(self.roll_deg))

  def T_palm_marker(self, object_y_mm: float) -> np.ndarray:
    """Object marker pose in the palm frame for the object at ``object_y_mm``."""
    return make_T(None, np.array(self.marker_offset_mm) + [0.0, object_y_mm, 0.0])

  def plates(self, object_y_mm: float) -> tuple[list[Plate], dict]:
    """The scene's plates (palm, reference marker, object box faces, object marker) and truth."""
    T_cam_palm = invert_T(self.T_palm_cam())
    plates = [Plate(T_cam_palm, *self.palm_mm, reflectance=self.palm_reflectance)]
    truth = {"T_cam_palm": T_cam_palm, "object_y_mm": float(object_y_mm)}
    if self.reference_marker_id is not None:
      T_cam_ref = T_cam_palm @ np.asarray(self.reference_T_palm_marker, float)
      plates.append(
        marker_plate(T_cam_ref, self.reference_size_mm, marker_id=self.reference_marker_id)
      )
      truth["T_cam_ref"] = T_cam_ref
    plates += box_plates(
      T_cam_palm @ make_T(None, [0.0, object_y_mm, self.object_size_mm[2] / 2]),
      self.object_size_mm,
      self.object_reflectance,
    )
    T_cam_marker = T_cam_palm @ self.T_palm_marker(object_y_mm)
    marker = marker_plate(
      T_cam_marker,
      self.marker_size_mm,
      kind=self.marker_kind,
      marker_id=self.marker_id,
      payload=self.marker_payload,
      plate_mm=self.plate_mm,
    )
    plates.append(marker)
    truth["T_cam_marker"] = T_cam_marker
    truth["T_palm_marker"] = self.T_palm_marker(object_y_mm)
    return plates, truth


def box_plates(T_cam_box: np.ndarray, size_mm: Sequence[float], reflectance: float) -> list[Plate]:
  """The faces of a box (centre pose ``T_cam_box``) that face the camera, shaded by their angle."""
  sx, sy, sz = size_mm
  faces = [  # (rotation of the face frame in the box frame, offset, width, height)
    (np.eye(3), (0, 0, sz / 2), sx, sy),
    (rot_x(90), (0, -sy / 2, 0), sx, sz),
    (rot_x(-90), (0, sy / 2, 0), sx, sz),
    (rot_y(90), (sx / 2, 0, 0), sz, sy),
    (rot_y(-90), (-sx / 2, 0, 0), sz, sy),
  ]
  out = []
  for R, t, w, h in faces:
    T = T_cam_box @ make_T(R, t)
    n, p = T[:3, 2], T[:3, 3]
    cos = -float(np.dot(n, p)) / float(np.linalg.norm(p))
    if cos > 1e-3:  # facing the camera
      out.append(Plate(T, w, h, reflectance=reflectance * (0.6 + 0.4 * cos)))
  return out


def render_hand(
  camera: CameraCalibration,
  scene: HandScene,
  object_y_mm: float,
  imaging: Imaging = Imaging(),
  rng: np.random.Generator | None = None,
  extra_plates: Sequence[Plate] = (),
) -> tuple[np.ndarray, dict]:
  """Renders the hand scene with the object at ``object_y_mm``; returns (frame, truth).

  ``truth`` holds ``T_cam_palm``, ``T_cam_marker``, ``T_palm_marker``, ``object_y_mm``, the
  marker pattern's corner pixels ``marker_corners_px [4, 2]`` (ArUco order), its shortest side
  ``marker_side_px``, ``marker_in_view`` (all corners at least 3 px inside the image; an
  occluding plate is not considered), and, when the scene has a reference marker,
  ``T_cam_ref`` and the same ``reference_*`` entries. ``extra_plates`` (occluders) are drawn
  last.
  """
  plates, truth = scene.plates(object_y_mm)
  frame = render(camera, [*plates, *extra_plates], imaging, rng)
  truth.update(_marker_truth(camera, truth["T_cam_marker"], scene.marker_size_mm, "marker"))
  if "T_cam_ref" in truth:
    ref = _marker_truth(camera, truth["T_cam_ref"], scene.reference_size_mm, "reference")
    # The object (box and marker plate) can hide the reference marker on the palm below it.
    sx, sy, sz = scene.object_size_mm
    box = np.array(
      [[x, y, z] for x in (-sx / 2, sx / 2) for y in (-sy / 2, sy / 2) for z in (0, sz)]
    )
    box[:, 1] += object_y_mm
    pw, ph = scene.plate_mm[0] / 2, scene.plate_mm[1] / 2
    plate = np.array([[x, y, 0.0] for x in (-pw, pw) for y in (-ph, ph)]) + scene.marker_offset_mm
    plate[:, 1] += object_y_mm
    hulls = [
      cv2.convexHull(project_points(camera, truth["T_cam_palm"], pts).astype(np.float32))
      for pts in (box, plate)
    ]
    # The whole plate must be clear: its white margin is what the marker's edges are seen against.
    q = scene.reference_size_mm * 2 / 3
    ref_plate = project_points(
      camera, truth["T_cam_ref"], np.array([[-q, q, 0], [q, q, 0], [q, -q, 0], [-q, -q, 0]])
    )
    hidden = any(
      cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0
      for hull in hulls
      for x, y in ref_plate
    )
    ref["reference_in_view"] = ref["reference_in_view"] and not hidden
    truth.update(ref)
  return frame, truth


def _marker_truth(camera: CameraCalibration, T: np.ndarray, size_mm: float, name: str) -> dict:
  s = size_mm / 2
  corners = project_points(camera, T, np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]]))
  w, h = camera.image_size
  inside = (
    np.all(corners >= 3) and np.all(corners[:, 0] <= w - 4) and np.all(corners[:, 1] <= h - 4)
  )
  return {
    f"{name}_corners_px": corners,
    f"{name}_side_px": float(np.min(np.linalg.norm(np.roll(corners, -1, 0) - corners, axis=1))),
    f"{name}_in_view": bool(inside),
  }


def random_board_poses(
  camera: CameraCalibration,
  board: tuple[int, int],
  square_mm: float,
  n: int,
  rng: np.random.Generator,
  distance_mm: tuple[float, float] = (350.0, 650.0),
  max_tilt_deg: float = 40.0,
) -> list[np.ndarray]:
  """``n`` varied chessboard poses (``T_cam_board`` for ``chessboard_plate``) fully in view.

  Tilts up to ``max_tilt_deg`` about both board axes give Zhang's method the perspective it
  needs; the whole board, margin included, stays 10 px inside the image.
  """
  w, h = camera.image_size
  cols, rows = board
  # The board's outline (one square of margin) in the board frame.
  outline = (
    np.array([[-2, -2, 0], [cols + 1, -2, 0], [cols + 1, rows + 1, 0], [-2, rows + 1, 0]], float)
    * square_mm
  )
  centre = board_points(board, square_mm).mean(axis=0)
  poses: list[np.ndarray] = []
  for _ in range(1000 * n):
    if len(poses) == n:
      break
    R = (
      rot_z(rng.uniform(-25, 25))
      @ rot_x(rng.uniform(-max_tilt_deg, max_tilt_deg))
      @ rot_y(rng.uniform(-max_tilt_deg, max_tilt_deg))
    )
    z = rng.uniform(*distance_mm)
    # Aim the board's centre at a random point of the central image area.
    u, v = rng.uniform(0.3 * w, 0.7 * w), rng.uniform(0.3 * h, 0.7 * h)
    ray = np.linalg.solve(camera.K, [u, v, 1.0])
    T = make_T(R, ray * z - R @ centre)
    px = project_points(camera, T, outline)
    cam_z = (outline @ R.T + T[:3, 3])[:, 2]
    if (
      np.all(cam_z > 50)
      and np.all(px >= 10)
      and np.all(px[:, 0] < w - 10)
      and np.all(px[:, 1] < h - 10)
    ):
      poses.append(T)
  if len(poses) < n:
    raise ValueError(f"found only {len(poses)} of {n} board poses in view; use a smaller board")
  return poses
