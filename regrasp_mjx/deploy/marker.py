"""Object position along the rail from a marker on the object (the paper's Algorithm 1).

Per frame: greyscale; detect the marker (ArUco, or a QR code as in the paper); refine its four
corners; undistort them; solve the marker pose with ``cv2.solvePnP`` (IPPE_SQUARE for ArUco,
IPPE for QR); move it into the palm frame; read the object's position along the rail.

Choices and why:

- **Points, not images, are undistorted.** Algorithm 1 undistorts the whole frame; undistorting
  only the detected edge points with the calibration (``cv2.undistortPoints``) gives the same
  pose, since PnP sees nothing but those points, and costs microseconds instead of a remap of
  every pixel. Detection runs on the distorted frame, which mild lens distortion does not hurt.
- **Corners come from fitted edges, not cornerSubPix.** Each side of the marker's black border
  is sampled across its width, the mid-grey crossing of every profile is an edge point, and a
  line is fitted to each side (in undistorted coordinates, where sides are straight); corners
  are the lines' intersections. ``cv2.cornerSubPix`` on a blurred convex corner is pulled
  inward (measured on synthetic frames: -0.24 px at 0.9 px blur, which shrinks a 50 px marker
  by 1% and pushes it 1% farther away); fitted edges are unbiased under symmetric blur
  (measured within 0.003 px). ``refine="subpix"`` and ``refine="none"`` remain for comparison.
- **Two ways into the palm frame.** ``palm_from_camera`` (``T_palm_cam``) is a calibrated
  extrinsic: right when the camera is fixed to the hand, or when the robot's kinematics give
  it each frame (``estimate(frame, palm_from_camera=...)``). A reference marker fixed on the
  palm instead measures it every frame: ``T_palm_cam = T_palm_ref inv(T_cam_ref)``; this needs
  no extrinsic calibration, but the reference's rotation error is multiplied by the distance
  from the reference to the object marker.
- **Rejection instead of guessing.** A marker smaller than ``min_side_px``, one whose corners
  lie within ``border_px`` of the image edge (possibly cut off), a pose that puts the object
  more than ``max_off_rail_mm`` away from the rail, or a missing reference all give
  ``detected=False`` with a reason and no position.
- **QR codes.** A QR code has three true corners and edges along data modules, so its pose
  comes from the 12 outer corners of its three finder squares (each found as a contour, then
  edge-fitted against grey levels read on the finder's thick centre and the quiet zone) and
  ``SOLVEPNP_IPPE``. OpenCV's QR detectors miss codes with modules under about 3 px; the
  frame (or tracked window) is then searched again upscaled 2x. A ``payload``, when given, is
  decoded when the code is acquired and trusted while it stays tracked: decoding small codes
  fails far more often than detecting them.
- **Region-of-interest tracking.** After a detection, the next frame is searched first in a
  window around the last corners (the object slides a few millimetres per control step), and
  the whole frame only when that fails.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import cv2
import numpy as np

from regrasp_mjx.deploy.calibrate import CameraCalibration

ARUCO_DICT = cv2.aruco.DICT_4X4_50
ARUCO_IDS = cv2.aruco.getPredefinedDictionary(ARUCO_DICT).bytesList.shape[0]
"""Ids in ARUCO_DICT (50): 0 .. ARUCO_IDS - 1."""
_IDENTITY = np.eye(3)
_NO_DIST = np.zeros(5)


@dataclasses.dataclass(frozen=True)
class Estimate:
  """The result of one frame. ``position_mm`` is None whenever ``detected`` is False."""

  detected: bool
  position_mm: float | None = None
  """Object position along the rail (palm y, mm): the paper's ``O_p``."""
  T_cam_marker: np.ndarray | None = None
  """Object marker pose in the camera frame (4x4, mm)."""
  reprojection_error_px: float | None = None
  """RMS distance between the measured corners and the solved pose's projection."""
  reason: str = ""
  """Why nothing was detected ("no marker", "marker too small", ...); empty when detected."""
  corners_px: np.ndarray | None = None
  """Refined corners ``[4, 2]`` in image pixels (ArUco order: top-left, clockwise)."""
  T_palm_marker: np.ndarray | None = None
  """Object marker pose in the palm frame (4x4, mm)."""


@dataclasses.dataclass
class _Quad:
  """One detected marker: rough corners, refined normalized corners, pose."""

  corners_px: np.ndarray
  side_px: float
  norm: np.ndarray | None = None
  poses: list | None = None  # [(T_cam_marker, reprojection error px), ...] best first


def _side_px(c: np.ndarray) -> float:
  return float(np.min(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)))


def _T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
  T = np.eye(4)
  T[:3, :3] = cv2.Rodrigues(rvec)[0]
  T[:3, 3] = np.asarray(tvec).reshape(3)
  return T


def _invert(T: np.ndarray) -> np.ndarray:
  Ti = np.eye(4)
  Ti[:3, :3] = T[:3, :3].T
  Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
  return Ti


def _as_T(T, name: str) -> np.ndarray:
  T = np.asarray(T, dtype=np.float64)
  if T.shape != (4, 4) or not np.all(np.isfinite(T)):
    raise ValueError(f"{name} must be a finite 4x4 transform, got shape {T.shape}")
  R = T[:3, :3]
  if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
    raise ValueError(f"{name} rotation is not orthonormal")
  return T


class MarkerEstimator:
  """Estimates the object position along the rail from one marker per frame.

  Args:
    camera: intrinsics and distortion of the frames' camera.
    marker_size_mm: side of the square pattern (ArUco: outer edge of the black border; QR:
      outer edge of the modules, quiet zone excluded).
    marker_id: ArUco id of the object marker (ignored for QR).
    kind: ``"aruco"`` or ``"qr"``.
    palm_from_camera: ``T_palm_cam`` (4x4, mm), or None to use a reference marker.
    reference_marker_id, reference_size_mm, reference_T_palm_marker: an ArUco marker fixed on
      the palm and its pose in the palm frame, used when ``palm_from_camera`` is None.
    marker_offset_mm: the marker pattern's centre relative to the object's reference point
      on the rail, in palm axes; its z is the marker's height above the palm.
    payload: for QR, the expected payload; a code carrying another is refused (None: any).
    qr_modules: modules across the QR code (21 for version 1; 4 * version + 17); by default
      taken from ``payload`` when given, else 21.
    dictionary: ArUco dictionary (default DICT_4X4_50).
    min_side_px: shortest accepted marker side in pixels.
    border_px: corners closer than this to the image edge are refused.
    max_off_rail_mm: refuse poses that put the object farther than this from the rail
      (palm x or z); None turns the check off.
    max_reprojection_px: refuse poses whose RMS corner residual exceeds this.
    refine: corner refinement: ``"edges"`` (default), ``"subpix"`` or ``"none"``.
    track: search a window around the last detection first.
  """

  def __init__(
    self,
    camera: CameraCalibration,
    marker_size_mm: float,
    marker_id: int = 0,
    kind: str = "aruco",
    *,
    palm_from_camera: np.ndarray | None = None,
    reference_marker_id: int | None = None,
    reference_size_mm: float | None = None,
    reference_T_palm_marker: np.ndarray | None = None,
    marker_offset_mm: Sequence[float] = (0.0, 0.0, 0.0),
    payload: str | None = None,
    qr_modules: int | None = None,
    dictionary: int = ARUCO_DICT,
    min_side_px: float = 15.0,
    border_px: float = 3.0,
    max_off_rail_mm: float | None = 25.0,
    max_reprojection_px: float = 1.0,
    refine: str = "edges",
    track: bool = True,
  ):
    if kind not in ("aruco", "qr"):
      raise ValueError(f"kind must be 'aruco' or 'qr', got {kind!r}")
    if refine not in ("edges", "subpix", "none"):
      raise ValueError(f"refine must be 'edges', 'subpix' or 'none', got {refine!r}")
    if not marker_size_mm > 0:
      raise ValueError(f"marker_size_mm must be > 0, got {marker_size_mm}")
    if (palm_from_camera is None) == (reference_marker_id is None):
      raise ValueError(
        "give exactly one way into the palm frame: palm_from_camera or reference_marker_id"
      )
    self.camera = camera
    self.kind = kind
    self.marker_id = int(marker_id)
    self.marker_size_mm = float(marker_size_mm)
    self.payload = payload
    self.min_side_px = float(min_side_px)
    self.border_px = float(border_px)
    self.max_off_rail_mm = max_off_rail_mm
    self.max_reprojection_px = float(max_reprojection_px)
    self.refine = refine
    self.track = track
    self.marker_offset_mm = np.asarray(marker_offset_mm, dtype=np.float64).reshape(3)
    self.T_palm_cam = (
      None if palm_from_camera is None else _as_T(palm_from_camera, "palm_from_camera")
    )
    self.reference_marker_id = reference_marker_id
    if reference_marker_id is not None:
      if reference_size_mm is None or not reference_size_mm > 0:
        raise ValueError("reference_size_mm (> 0) is needed with reference_marker_id")
      if reference_T_palm_marker is None:
        raise ValueError("reference_T_palm_marker is needed with reference_marker_id")
      if reference_marker_id == marker_id and kind == "aruco":
        raise ValueError("the reference marker needs an id of its own")
      self.reference_size_mm = float(reference_size_mm)
      self.T_palm_ref = _as_T(reference_T_palm_marker, "reference_T_palm_marker")
    d = cv2.aruco.getPredefinedDictionary(dictionary)
    n_ids = d.bytesList.shape[0]
    for what, mid in (("marker_id", marker_id), ("reference_marker_id", reference_marker_id)):
      aruco = kind == "aruco" or what == "reference_marker_id"  # a reference is ArUco
      if aruco and mid is not None and not 0 <= mid < n_ids:
        raise ValueError(
          f"{what} must be in [0, {n_ids - 1}] (the ArUco dictionary's ids), got {mid}"
        )
    params = cv2.aruco.DetectorParameters()
    # Our own refinement follows; the detector's only job is to find and identify the quad.
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
    # The white plate's outline (a quad just outside the marker when the plate's margin is
    # thin and its surround darker) is otherwise grouped with the marker and wins: measured
    # as 2 missed detections in 385 close-range synthetic frames at the default 0.125.
    params.minMarkerDistanceRate = 0.02
    self._aruco = cv2.aruco.ArucoDetector(d, params)
    self._aruco_modules = d.markerSize + 2
    # The ArUco-based QR detector finds small, blurred codes far more often than the classic
    # one (synthetic frames at 0.55-0.6 m: 15/20 against 2/20); the classic one is the fallback.
    self._qr = (cv2.QRCodeDetectorAruco(), cv2.QRCodeDetector())
    self._qr_decoder = cv2.QRCodeDetector()
    self._qr_modules = 21
    if qr_modules is not None:
      if qr_modules < 21 or (qr_modules - 17) % 4:
        raise ValueError(f"qr_modules must be 4 * version + 17 (21, 25, ...), got {qr_modules}")
      self._qr_modules = int(qr_modules)
    elif kind == "qr" and payload:
      code = cv2.QRCodeEncoder.create().encode(payload)
      self._qr_modules = int(np.ptp(np.argwhere(code < 128)[:, 0])) + 1
    self._roi: dict[str, tuple[int, int, int, int] | None] = {"object": None, "reference": None}
    self._qr_verified = False
    w, h = camera.image_size
    self._size = (w, h)

  # -- public ------------------------------------------------------------------------------

  def reset(self) -> None:
    """Forgets the tracked windows (the next frame is searched whole)."""
    self._roi = {k: None for k in self._roi}
    self._qr_verified = False

  def estimate(self, frame: np.ndarray, palm_from_camera: np.ndarray | None = None) -> Estimate:
    """Estimates the object position in one frame (greyscale or BGR ``uint8``).

    ``palm_from_camera`` overrides the configured extrinsic for this frame (a camera that
    moves with the wrist, from the robot's kinematics).
    """
    gray = self._gray(frame)
    obj, reason = self._find(gray, "object")
    if obj is None:
      return Estimate(False, reason=reason)
    if palm_from_camera is not None:
      T_palm_cam = _as_T(palm_from_camera, "palm_from_camera")
    elif self.T_palm_cam is not None:
      T_palm_cam = self.T_palm_cam
    else:
      ref, why = self._find(gray, "reference")
      if ref is None:
        return Estimate(
          False, reason=f"reference marker missing ({why})", reprojection_error_px=obj.poses[0][1]
        )
      (T_cam_obj, err), (T_cam_ref, _) = _consistent_pair(obj.poses, ref.poses)
      T_palm_cam = self.T_palm_ref @ _invert(T_cam_ref)
      obj.poses = [(T_cam_obj, err)]
    T_cam_marker, err = obj.poses[0]
    T_palm_marker = T_palm_cam @ T_cam_marker
    p_obj = T_palm_marker[:3, 3] - self.marker_offset_mm
    if (
      self.max_off_rail_mm is not None and max(abs(p_obj[0]), abs(p_obj[2])) > self.max_off_rail_mm
    ):
      return Estimate(
        False,
        reason=f"pose off the rail (x {p_obj[0]:.1f} mm, z {p_obj[2]:.1f} mm)",
        T_cam_marker=T_cam_marker,
        reprojection_error_px=err,
      )
    return Estimate(
      True,
      position_mm=float(p_obj[1]),
      T_cam_marker=T_cam_marker,
      reprojection_error_px=err,
      corners_px=obj.corners_px,
      T_palm_marker=T_palm_marker,
    )

  # -- detection -----------------------------------------------------------------------------

  def _gray(self, frame: np.ndarray) -> np.ndarray:
    frame = np.asarray(frame)
    w, h = self._size
    if frame.shape[:2] != (h, w):
      raise ValueError(
        f"frame is {frame.shape[1] if frame.ndim > 1 else '?'}x{frame.shape[0]} but the "
        f"calibration is for {w}x{h}"
      )
    if frame.dtype != np.uint8:
      raise ValueError(f"frame must be uint8, got {frame.dtype}")
    if frame.ndim == 3 and frame.shape[2] == 3:
      return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    if frame.ndim == 3 and frame.shape[2] == 1:
      return frame[:, :, 0]
    if frame.ndim != 2:
      raise ValueError(f"frame must be HxW or HxWx3, got shape {frame.shape}")
    return frame

  def _find(self, gray: np.ndarray, which: str) -> tuple[_Quad | None, str]:
    """Detects, checks, refines and solves one marker; tracks its window."""
    quad = None
    roi = self._roi[which] if self.track else None
    if roi is not None:
      quad = self._detect(gray, which, roi)
    if quad is None:
      quad = self._detect(gray, which, None)
    if quad is None:
      self._roi[which] = None
      if which == "object":
        self._qr_verified = False
      return None, "no marker"
    self._roi[which] = self._window(quad)
    if quad.side_px < self.min_side_px:
      return None, f"marker too small ({quad.side_px:.0f} px < {self.min_side_px:.0f} px)"
    w, h = self._size
    c, b = quad.corners_px, self.border_px
    if np.any(c < b) or np.any(c[:, 0] > w - 1 - b) or np.any(c[:, 1] > h - 1 - b):
      return None, "marker at the image border (may be cut off)"
    if which == "object" and self.kind == "qr" and self.payload is not None:
      # Decoding a small code is slow and often fails where detection works (synthetic frames
      # at 0.25-0.6 m: 26 of 40 decoded), so the payload is checked when a code is acquired
      # and trusted while it stays tracked.
      if not (self._qr_verified and self.track):
        text = _decode_qr(self._qr_decoder, gray, quad.corners_px)
        if text != self.payload:
          self._roi[which] = None
          return (
            None,
            "QR payload unreadable" if not text else f"QR payload {text!r} is not {self.payload!r}",
          )
        self._qr_verified = True
    size = self.marker_size_mm if which == "object" else self.reference_size_mm
    modules = (
      self._aruco_modules if (which == "reference" or self.kind == "aruco") else self._qr_modules
    )
    why = self._refine_and_solve(gray, quad, size, modules, which)
    return (None, why) if why else (quad, "")

  def _window(self, quad: _Quad) -> tuple[int, int, int, int]:
    w, h = self._size
    m = max(20.0, 0.75 * quad.side_px)
    (x0, y0), (x1, y1) = quad.corners_px.min(axis=0) - m, quad.corners_px.max(axis=0) + m
    return (max(0, int(x0)), max(0, int(y0)), min(w, int(x1) + 1), min(h, int(y1) + 1))

  def _detect(self, gray: np.ndarray, which: str, roi) -> _Quad | None:
    x0, y0 = 0, 0
    img = gray
    if roi is not None:
      x0, y0, x1, y1 = roi
      img = gray[y0:y1, x0:x1]
    if which == "object" and self.kind == "qr":
      c = _detect_qr(self._qr, img)
      if c is None:
        return None
      c = c + (x0, y0)
      return _Quad(c, _side_px(c))
    corners, ids, _ = self._aruco.detectMarkers(img)
    if ids is None:
      return None
    want = self.marker_id if which == "object" else self.reference_marker_id
    found = [
      c.reshape(4, 2).astype(np.float64) + (x0, y0)
      for c, i in zip(corners, ids.ravel(), strict=True)
      if i == want
    ]
    if not found:
      return None
    # Two markers with the object's id cannot both be the object; take the largest (nearest).
    c = max(found, key=_side_px)
    return _Quad(c, _side_px(c))

  # -- refinement and pose -------------------------------------------------------------------

  def _refine_and_solve(self, gray, quad: _Quad, size_mm: float, modules: int, which: str) -> str:
    """Refines the corners and solves the pose into ``quad``; returns why not, or ''."""
    K, dist = self.camera.K, self.camera.dist
    s = size_mm / 2
    obj = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], dtype=np.float64)
    is_qr = which == "object" and self.kind == "qr"
    if is_qr and self.refine == "edges":
      found = _qr_finder_points(gray, quad.corners_px, modules, K, dist)
      if found is None:
        return "QR finder pattern edges not found (occluded or too blurred?)"
      uv, norm = found
      # Module coordinates (u right, v down from the code's top-left) -> marker frame mm.
      pts = np.column_stack(
        [(uv[:, 0] / modules - 0.5) * size_mm, (0.5 - uv[:, 1] / modules) * size_mm]
      )
      pts = np.column_stack([pts, np.zeros(len(pts))])
      flag = cv2.SOLVEPNP_IPPE
    else:
      if self.refine == "edges":
        norm = _edge_corners(gray, quad.corners_px, quad.side_px / modules, K, dist)
        if norm is None:
          return "marker edges not found (occluded or too blurred?)"
      else:
        c = quad.corners_px.astype(np.float32).reshape(-1, 1, 2)
        if self.refine == "subpix":
          win = int(np.clip(quad.side_px / modules / 2, 2, 5))
          crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
          c = cv2.cornerSubPix(gray, c, (win, win), (-1, -1), crit)
        norm = cv2.undistortPoints(c.astype(np.float64), K, dist).reshape(4, 2)
      pts = obj
      flag = cv2.SOLVEPNP_IPPE if is_qr else cv2.SOLVEPNP_IPPE_SQUARE
    measured_px = _distort(norm, K, dist)
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
      pts, norm.reshape(-1, 1, 2), _IDENTITY, _NO_DIST, flags=flag
    )
    poses = []
    for r, t in zip(rvecs[:n], tvecs[:n], strict=True):
      proj, _ = cv2.projectPoints(pts, r, t, K, dist)
      err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - measured_px) ** 2, axis=1))))
      poses.append((_T(r, t), err, r, t))
    if not poses:
      return "no pose solution"
    poses.sort(key=lambda p: p[1])
    corners, _ = cv2.projectPoints(obj, poses[0][2], poses[0][3], K, dist)
    corners = corners.reshape(4, 2)
    # A refinement that moves a corner by more than a module has locked onto something else.
    # (A QR detector's bottom-right corner is extrapolated, often pixels off: not compared.)
    check = [0, 1, 3] if is_qr else [0, 1, 2, 3]
    moved = np.linalg.norm(corners[check] - quad.corners_px[check], axis=1)
    if np.max(moved) > max(3.0, quad.side_px / modules):
      return f"refined corners {np.max(moved):.1f} px from the detected ones"
    # A quad that is no square in perspective (a partly covered border that the detector
    # still accepted) leaves a residual no square pose can explain.
    if poses[0][1] > self.max_reprojection_px:
      return f"reprojection error {poses[0][1]:.2f} px > {self.max_reprojection_px} px"
    quad.corners_px = corners
    quad.poses = [(T, e) for T, e, _, _ in poses]
    return ""


def _detect_qr(detectors, img: np.ndarray) -> np.ndarray | None:
  """Rough QR corners ``[4, 2]`` (code order: top-left, clockwise) or None.

  OpenCV's QR detectors miss codes whose modules are under about 3 px (a 50 mm version-1 code
  beyond 0.42 m at 615 px focal length); on the image upscaled 2x they find them (measured: 15
  of 15 synthetic misses recovered), so that is the fallback.
  """
  for scale in (1, 2):
    im = img if scale == 1 else cv2.resize(img, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR)
    for det in detectors:
      ok, pts = det.detect(im)
      if ok and pts is not None:
        # Pixel centres: x_original = (x_upscaled + 0.5) / 2 - 0.5.
        return (pts.reshape(4, 2).astype(np.float64) + 0.5) / scale - 0.5
  return None


def _decode_qr(decoder, gray: np.ndarray, c: np.ndarray) -> str:
  """The payload of the QR code at corners ``c`` ('' when unreadable).

  Decodes a crop around the code, at 1x then upscaled 2x (small modules decode far more often
  upscaled).
  """
  h, w = gray.shape
  m = 0.3 * _side_px(c) + 4
  x0, y0 = np.maximum(np.floor(c.min(axis=0) - m).astype(int), 0)
  x1, y1 = np.minimum(np.ceil(c.max(axis=0) + m).astype(int) + 1, (w, h))
  crop = gray[y0:y1, x0:x1]
  for scale in (1, 2):
    im = crop if scale == 1 else cv2.resize(crop, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR)
    try:
      text = decoder.detectAndDecode(im)[0]
    except cv2.error:
      text = ""
    if text:
      return text
  return ""


def _consistent_pair(obj_poses, ref_poses):
  """Picks the object and reference solutions whose normals agree best.

  Both markers lie face-up on the palm, so their normals are parallel; IPPE returns two
  solutions per marker, and for a small or nearly frontal marker the wrong one can fit
  almost as well. Solutions fitting worse than twice the best (+0.1 px) are not considered.
  """

  def plausible(poses):
    best = poses[0][1]
    return [p for p in poses if p[1] <= 2 * best + 0.1]

  pairs = [(o, r) for o in plausible(obj_poses) for r in plausible(ref_poses)]
  return max(pairs, key=lambda pr: float(pr[0][0][:3, 2] @ pr[1][0][:3, 2]))


def _distort(norm: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
  """Normalized image points ``[N, 2]`` to distorted pixels."""
  pts = np.hstack([norm, np.ones((len(norm), 1))]).reshape(-1, 1, 3)
  px, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, dist)
  return px.reshape(-1, 2)


def _edge_corners(
  gray: np.ndarray,
  c: np.ndarray,
  module_px: float,
  K: np.ndarray,
  dist: np.ndarray,
  levels: tuple[float, float] | None = None,
) -> np.ndarray | None:
  """Corners (normalized, undistorted ``[4, 2]``) from lines fitted to a dark square's sides.

  Each side of the rough quad ``c`` is crossed by intensity profiles running outward from 0.6
  module inside it. On each profile the first dark-to-bright crossing is the square's outer
  edge: scanning outward from inside finds it whether the rough side lies on the edge or
  inside the border module (the detector sometimes returns the inner outline of its
  thresholded band). The edge point is where the profile crosses the mid-level of the dark
  and bright levels read just either side of it, which is unbiased for a symmetric blur of a
  straight edge. A border only a few pixels wide never reaches its true dark level once
  blurred, and the mid-level of what it does reach lies outward of the edge (0.3 px at 2.6 px
  modules); ``levels=(dark, bright)`` measured on thick regions elsewhere avoids that.
  Profiles without a clean crossing (a QR code's light edge modules, an occluder) are
  dropped, a line is fitted to each side in undistorted coordinates, where sides are
  straight, and the corners are the intersections of adjacent lines. All four sides are
  processed together: this runs every frame.
  """
  m = float(module_px)
  step = np.float32(0.25)
  offs = np.arange(-max(0.6 * m, 1.5), max(1.0 * m, 2.5) + 1e-9, step, dtype=np.float32)
  a, b = c, np.roll(c, -1, axis=0)
  L = np.linalg.norm(b - a, axis=1)
  if np.any(L < 4):
    return None
  t = (b - a) / L[:, None]
  n = np.column_stack([-t[:, 1], t[:, 0]])
  n *= np.sign(np.sum(n * ((a + b) / 2 - c.mean(axis=0)), axis=1))[:, None]  # outward
  s = np.linspace(0.12, 0.88, int(np.clip(L.min() / 1.5, 8, 60)))
  pts = (a[:, None, :] + s[None, :, None] * (b - a)[:, None, :]).reshape(-1, 2)  # [4*S, 2]
  nn = np.repeat(n, len(s), axis=0)
  side = np.repeat(np.arange(4), len(s))
  prof = _sample(gray, pts, nn, offs)
  if levels is None:
    lo, hi = np.percentile(prof.reshape(4, -1), [5, 95], axis=1)
  else:
    lo, hi = np.full(4, levels[0]), np.full(4, levels[1])
  if np.any(hi - lo < 20):
    return None
  mid = (0.5 * (lo + hi))[side][:, None].astype(np.float32)
  up = (prof[:, :-1] < mid) & (prof[:, 1:] >= mid)
  ok = up.any(axis=1)
  o = offs[up.argmax(axis=1)] + 0.5 * step  # first crossing, to half a sample
  if levels is None:
    # Local levels 0.45..0.9 module (at most 2..3.5 px) either side of the crossing.
    w1, w2 = min(2.0, 0.45 * m), min(3.5, 0.9 * m)
    rel = np.concatenate([np.linspace(-w2, -w1, 4), np.linspace(w1, w2, 4)]).astype(np.float32)
    local = _sample(gray, pts, nn, rel, o)
    dark, bright = local[:, :4].mean(axis=1), local[:, 4:].mean(axis=1)
    ok &= bright - dark > 0.5 * (hi - lo)[side]
    mid = (0.5 * (dark + bright))[:, None]
  # Sub-sample crossing of the mid-level within +-1 px of the first estimate.
  fine = np.arange(-1.0, 1.0 + 1e-9, step, dtype=np.float32)
  p = _sample(gray, pts, nn, fine, o)
  cross = (p[:, :-1] < mid) & (p[:, 1:] >= mid)
  ok &= cross.any(axis=1)
  k = np.where(cross, np.abs(fine[:-1] + 0.5 * step)[None, :], np.inf).argmin(axis=1)
  rows = np.arange(len(pts))
  p0, p1 = p[rows, k], p[rows, k + 1]
  frac = np.clip((mid[:, 0] - p0) / np.maximum(p1 - p0, 1e-6), 0, 1)
  o = o + fine[k] + frac * step
  if np.any(np.bincount(side[ok], minlength=4) < 4):
    return None
  if levels is None:
    # The quiet zone is equally bright all around a marker; a side whose edge contrast is
    # much lower than the others' borders on something else (a finger, the object's shadow).
    contrast = np.array([np.median((bright - dark)[ok & (side == i)]) for i in range(4)])
    if contrast.min() < 0.6 * contrast.max():
      return None
  edge = pts + o[:, None] * nn
  en = cv2.undistortPoints(edge.reshape(-1, 1, 2).astype(np.float64), K, dist).reshape(-1, 2)
  mu, d = _fit_lines(en, side, ok.astype(np.float64))
  # Corner i is where side i-1 (ending at it) meets side i (starting at it).
  p1, d1, p2, d2 = np.roll(mu, 1, axis=0), np.roll(d, 1, axis=0), mu, d
  det = d1[:, 1] * d2[:, 0] - d1[:, 0] * d2[:, 1]
  if np.any(np.abs(det) < 1e-9):
    return None
  r = p2 - p1
  s1 = (r[:, 1] * d2[:, 0] - r[:, 0] * d2[:, 1]) / det
  return p1 + s1[:, None] * d1


def _fit_lines(p: np.ndarray, side: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Total-least-squares lines ``(points [4, 2], directions [4, 2])`` through weighted points.

  Points more than 4 robust sigmas from a side's first fit are dropped for the second.
  """
  for it in range(2):
    sw = np.bincount(side, w, 4)
    mu = np.column_stack([np.bincount(side, w * p[:, 0], 4), np.bincount(side, w * p[:, 1], 4)])
    mu /= sw[:, None]
    q = p - mu[side]
    sxx = np.bincount(side, w * q[:, 0] ** 2, 4)
    syy = np.bincount(side, w * q[:, 1] ** 2, 4)
    sxy = np.bincount(side, w * q[:, 0] * q[:, 1], 4)
    ang = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # principal axis of the 2x2 scatter
    d = np.column_stack([np.cos(ang), np.sin(ang)])
    if it == 1:
      break
    r = np.abs(q[:, 0] * -d[side, 1] + q[:, 1] * d[side, 0])
    for i in range(4):
      sel = (side == i) & (w > 0)
      mad = np.median(r[sel]) + 1e-12
      far = sel & (r > 4 * 1.4826 * mad)
      if sel.sum() - far.sum() >= 4:
        w = np.where(far, 0.0, w)
  return mu, d


def _sample(
  gray: np.ndarray, pts: np.ndarray, n: np.ndarray, offs: np.ndarray, base: np.ndarray | None = None
) -> np.ndarray:
  """Bilinear samples ``[len(pts), len(offs)]`` at ``pts + (base + offs) * n`` (n per point)."""
  o = offs[None, :] if base is None else base[:, None] + offs[None, :]
  mx = (pts[:, None, 0] + o * n[:, None, 0]).astype(np.float32)
  my = (pts[:, None, 1] + o * n[:, None, 1]).astype(np.float32)
  return cv2.remap(gray, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(
    np.float32
  )


def _qr_finder_points(
  gray: np.ndarray, rough: np.ndarray, modules: int, K: np.ndarray, dist: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
  """The 12 outer corners of a QR code's three finder patterns, from fitted edges.

  A QR code has only three true corners, and its edges run along data modules that may be
  light, so the code's own outline cannot be fitted; each 7x7-module finder square, though,
  has four clean edges (a dark module inside, the white separator or quiet zone outside).
  The squares are predicted from the detector's top-left, top-right and bottom-left corners
  (its bottom-right one is a guess), refined, and predicted again from the homography of all
  twelve refined corners for a second pass. Returns (module coordinates ``[12, 2]``,
  normalized undistorted image points ``[12, 2]``).
  """
  n = float(modules)
  starts = [(0.0, 0.0), (n - 7, 0.0), (0.0, n - 7)]
  uv = np.array(
    [[u + du, v + dv] for u, v in starts for du, dv in ((0, 0), (7, 0), (7, 7), (0, 7))]
  )
  A = cv2.getAffineTransform(
    np.float32([[0, 0], [n, 0], [0, n]]), rough[[0, 1, 3]].astype(np.float32)
  )
  pred = uv @ A[:, :2].T + A[:, 2]
  # Perspective moves the squares off the affine prediction by up to a module or so: find
  # each one's outline first.
  for k in range(3):
    q = _find_square(gray, pred[4 * k : 4 * k + 4])
    if q is None:
      return None
    pred[4 * k : 4 * k + 4] = q
  levels = [_finder_levels(gray, pred[4 * k : 4 * k + 4], k) for k in range(3)]
  norm = None
  for _ in range(2):
    out = []
    for k in range(3):
      q = pred[4 * k : 4 * k + 4]
      side = float(np.min(np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1)))
      c = _edge_corners(gray, q, side / 7, K, dist, levels[k])
      if c is None:
        return None
      out.append(c)
    norm = np.vstack(out)
    H, _ = cv2.findHomography(uv, norm, 0)
    if H is None:
      return None
    h = np.column_stack([uv, np.ones(len(uv))]) @ H.T
    pred = _distort(h[:, :2] / h[:, 2:], K, dist)
  return uv, norm


def _finder_levels(gray: np.ndarray, quad: np.ndarray, which: int) -> tuple[float, float]:
  """Dark and bright grey levels around a finder square ``quad`` (its corners, module units 0..7).

  Dark: the 3x3-module centre. Bright: the quiet zone 1.5 modules outside the square's two
  sides on the code's outline (``which``: 0 top-left, 1 top-right, 2 bottom-left finder).
  """
  H = cv2.getPerspectiveTransform(
    np.float32([[0, 0], [7, 0], [7, 7], [0, 7]]), quad.astype(np.float32)
  )
  g = np.linspace(2.7, 4.3, 4)
  dark_uv = np.array([[u, v] for u in g for v in g])
  t = np.linspace(1.0, 6.0, 6)
  out_u, out_v = (-1.5, -1.5) if which == 0 else (8.5, -1.5) if which == 1 else (-1.5, 8.5)
  bright_uv = np.vstack(
    [np.column_stack([t, np.full(6, out_v)]), np.column_stack([np.full(6, out_u), t])]
  )

  def grey(uv):
    p = cv2.perspectiveTransform(uv.reshape(-1, 1, 2).astype(np.float32), H).reshape(-1, 1, 2)
    v = cv2.remap(gray, p[..., 0], p[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return float(np.median(v))

  return grey(dark_uv), grey(bright_uv)


def _find_square(gray: np.ndarray, pred: np.ndarray) -> np.ndarray | None:
  """The dark square outline (a finder pattern) nearest a predicted quad ``[4, 2]``, same order.

  Otsu-thresholds a window around the prediction and takes the 4-vertex contour whose area
  and centre are closest to the prediction's.
  """
  h, w = gray.shape
  side = float(np.min(np.linalg.norm(np.roll(pred, -1, axis=0) - pred, axis=1)))
  m = 0.4 * side
  x0, y0 = np.maximum(np.floor(pred.min(axis=0) - m).astype(int), 0)
  x1, y1 = np.minimum(np.ceil(pred.max(axis=0) + m).astype(int) + 1, (w, h))
  roi = gray[y0:y1, x0:x1]
  if roi.size == 0:
    return None
  _, bw = cv2.threshold(roi, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
  contours, _ = cv2.findContours(bw, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
  area = cv2.contourArea(pred.astype(np.float32))
  centre = pred.mean(axis=0) - (x0, y0)
  best, best_cost = None, np.inf
  for cnt in contours:
    a = cv2.contourArea(cnt)
    if not 0.5 * area < a < 2.0 * area:
      continue
    poly = cv2.approxPolyDP(cnt, 0.06 * cv2.arcLength(cnt, True), True).reshape(-1, 2)
    if len(poly) != 4 or not cv2.isContourConvex(poly):
      continue
    cost = np.linalg.norm(poly.mean(axis=0) - centre) / side + abs(np.log(a / area))
    if cost < best_cost:
      best, best_cost = poly.astype(np.float64) + (x0, y0), cost
  if best is None or best_cost > 0.5:
    return None
  # Match the contour's vertices to the predicted corners (nearest, as a cyclic shift).
  d = [np.sum(np.linalg.norm(np.roll(best, -r, axis=0) - pred, axis=1)) for r in range(4)]
  d += [np.sum(np.linalg.norm(np.roll(best[::-1], -r, axis=0) - pred, axis=1)) for r in range(4)]
  r = int(np.argmin(d))
  return np.roll(best, -r, axis=0) if r < 4 else np.roll(best[::-1], -(r - 4), axis=0)
