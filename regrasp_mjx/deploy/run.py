"""The deployment controller: camera frame -> marker estimate -> policy -> PD -> UDP COMMAND.

``python -m regrasp_mjx.deploy.run --policy P --robot HOST:PORT --camera SOURCE
--calibration camera.json [--trials N] [--log out.csv]`` runs re-grasp trials against a robot
that speaks ``docs/PROTOCOL.md``: the real hand, or ``python -m regrasp_mjx.deploy.simrobot``.
A trial is a RESET (resent until ACKed), then one tick per control period:

1. the newest FEEDBACK gives the wrist angle W_p; every camera frame, as it arrives, goes
   through the marker estimator and gives O_p;
2. while approaching, if both are younger than ``hold_s`` the policy sees
   [W_p, O_p, G_p, |O_p - G_p|] and moves its wrist target by one 0.01 rad step (or holds);
3. ``pd.SafetyFilter`` turns the target into the COMMAND (the paper's PD, Kp = 0.1), holding
   the last safe command when feedback or the marker is late and latching STOP when either is
   older than ``stop_s`` or the robot reports a fault;
4. once the estimate is within the grip radius of the goal the grip closes, the wrist holds for
   ``grip_s`` and then returns to where it started.

Every tick is a CSV row (``--log``), every trial a summary line (and a JSON line with
``--summary``). Nothing but ``SafetyFilter``'s output is ever sent, and every COMMAND is
checked once more just before it leaves (``command_ok``), so no input can put a non-finite or
out-of-range command on the wire.

Time. Every time here is read from one ``ScaledClock``: ``time.monotonic() * factor``. The
simulated robot takes the same ``--realtime-factor``, so two processes on one host agree on a
clock that runs ``factor`` times faster than the wall, and every duration (control period,
hold and stop times, camera latency) keeps its meaning in simulated seconds.

Camera sources. ``udp:HOST:PORT`` subscribes to the simulated robot's frame stream (JPEG
datagrams, format below); any other SOURCE goes to ``camera.open_source`` and is read by a
thread that keeps the newest frame (stamped when the thread got it).

Frame stream (``udp:``): the client sends a 6-byte SUBSCRIBE datagram ``b"RGFS"`` + u16
version to the server every ``SUBSCRIBE_EVERY_S``; the server streams frames to every client
heard from within ``SUBSCRIPTION_S``. A frame is one datagram (at most 65,507 bytes)::

  magic "RGFM" | version u16 | reserved u16 | seq u32 | t_capture f64 | t_send f64 |
  n u32 | n bytes of greyscale JPEG | crc32 u32 (of every byte before it)

``t_capture`` is the exposure time in the sender's clock; a client adds its
``clock_offset_s`` (0: one host, the stream's intended use). The client drops datagrams that fail the checks, frames stamped more than ``FRAME_FUTURE_S`` after their receipt, and frames not newer than the newest it accepted.

Imports numpy, OpenCV and the standard library only.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import functools
import json
import math
import os
import pathlib
import select
import socket
import struct
import sys
import threading
import time
import zlib
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import cv2
import numpy as np

from regrasp_mjx import cmdline, io
from regrasp_mjx.deploy import camera as camera_lib
from regrasp_mjx.deploy import link, pd, protocol, slide
from regrasp_mjx.deploy.calibrate import CameraCalibration
from regrasp_mjx.deploy.marker import Estimate, MarkerEstimator
from regrasp_mjx.deploy.policy import NumpyPolicy, action_labels, load_policy, save_policy

# ---------------------------------------------------------------------------------------------
# Time.


class ScaledClock:
  """``time.monotonic() * factor``: simulated seconds that run ``factor`` times the wall's."""

  def __init__(self, factor: float = 1.0):
    if not (math.isfinite(factor) and factor > 0):
      raise ValueError(f"realtime factor must be finite and > 0, got {factor}")
    self.factor = float(factor)

  def __call__(self) -> float:
    return time.monotonic() * self.factor

  def wall(self, duration: float) -> float:
    """Wall seconds of a clock duration."""
    return max(0.0, duration) / self.factor

  def sleep(self, duration: float) -> None:
    time.sleep(self.wall(duration))


# ---------------------------------------------------------------------------------------------
# The frame stream of the simulated robot.

FRAME_MAGIC = b"RGFM"
SUBSCRIBE_MAGIC = b"RGFS"
FRAME_VERSION = 1
FRAME_HEADER = struct.Struct("<4sHHIddI")
FRAME_CRC = struct.Struct("<I")
SUBSCRIBE = SUBSCRIBE_MAGIC + struct.pack("<H", FRAME_VERSION)
MAX_DATAGRAM = 65507
"""The largest UDP payload over IPv4; a frame that does not fit is re-encoded at lower quality."""
SUBSCRIBE_EVERY_S = 0.25
"""How often a client renews its subscription (clock seconds)."""
SUBSCRIPTION_S = 1.0
"""A server streams to a client for this long after its last SUBSCRIBE (clock seconds)."""
FRAME_FUTURE_S = 0.1
"""A frame captured (``t_capture`` + the client's offset) more than this after the client
received it is dropped as ``future``: a sender clock that stepped, or a corrupt stamp, would
otherwise be the newest frame for good and every later frame ``old``."""


class Frame(NamedTuple):
  """One camera frame as the controller sees it."""

  image: np.ndarray
  """Greyscale (or BGR) uint8."""
  t_capture: float
  """Exposure time, controller clock."""
  seq: int
  t_received: float


def encode_frame(image: np.ndarray, seq: int, t_capture: float, quality: int = 85) -> bytes:
  """JPEG-compresses ``image`` into a frame datagram body (t_send filled by ``stamp_frame``).

  Lowers the JPEG quality in steps of 10 until the datagram fits ``MAX_DATAGRAM``; raises
  ValueError if even quality 5 does not fit.
  """
  overhead = FRAME_HEADER.size + FRAME_CRC.size
  q = int(quality)
  while True:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, q])
    if not ok:
      raise ValueError("JPEG encoding failed")
    if len(buf) + overhead <= MAX_DATAGRAM:
      break
    if q <= 5:
      raise ValueError(f"frame does not fit a datagram even at JPEG quality {q}")
    q = max(5, q - 10)
  head = FRAME_HEADER.pack(FRAME_MAGIC, FRAME_VERSION, 0, seq % (1 << 32), t_capture, 0.0, len(buf))
  return head + buf.tobytes()


def stamp_frame(body: bytes, t_send: float) -> bytes:
  """Sets ``t_send`` of an ``encode_frame`` body and appends the CRC: the datagram to send."""
  data = bytearray(body)
  struct.pack_into("<d", data, 20, t_send)
  return bytes(data) + FRAME_CRC.pack(zlib.crc32(data))


def parse_frame(data: bytes | memoryview) -> tuple[int, float, float, memoryview] | str:
  """Checks a frame datagram; returns (seq, t_capture, t_send, jpeg bytes) or the reason."""
  data = memoryview(data)
  n = len(data)
  if n < FRAME_HEADER.size + FRAME_CRC.size:
    return "short"
  magic, version, _, seq, t_capture, t_send, size = FRAME_HEADER.unpack_from(data)
  if magic != FRAME_MAGIC:
    return "bad_magic"
  if version != FRAME_VERSION:
    return "bad_version"
  if n != FRAME_HEADER.size + size + FRAME_CRC.size:
    return "bad_length"
  if FRAME_CRC.unpack_from(data, n - FRAME_CRC.size)[0] != zlib.crc32(data[: n - FRAME_CRC.size]):
    return "bad_crc"
  if not (math.isfinite(t_capture) and math.isfinite(t_send)):
    return "non_finite"
  return seq, t_capture, t_send, data[FRAME_HEADER.size : n - FRAME_CRC.size]


class UdpFrameSource:
  """Subscribes to a frame server and returns its newest frame from ``poll``.

  Only the newest datagram of a burst is JPEG-decoded (older ones are superseded), so a
  backlog costs no decoding. Datagrams from any address but ``server`` (resolved once, as
  ``link.UdpEndpoint``'s peer) are dropped as ``foreign``: another sender on the network cannot
  put frames, hence object positions, into the loop. ``counts``: received, accepted, old (not
  newer than the last accepted), future (stamped over ``FRAME_FUTURE_S`` after its receipt),
  foreign, decode_error (a JPEG that OpenCV cannot or will not decode) and one key per parse
  reason.
  """

  def __init__(
    self,
    server: link.Address,
    *,
    clock: Callable[[], float] = time.monotonic,
    bind: link.Address = (link.LOOPBACK, 0),
  ):
    self.server = link.resolve(server)  # before the socket: nothing to leak
    self.clock = clock
    self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
      self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
      self._sock.bind(bind)
      self._sock.setblocking(False)
    except OSError:
      self._sock.close()
      raise
    self.clock_offset_s = 0.0
    """Client clock minus server clock, added to every frame's ``t_capture``."""
    self._buf = bytearray(MAX_DATAGRAM + 1)
    self._last_sub = -math.inf
    self._newest_t = -math.inf
    self.counts: dict[str, int] = dict.fromkeys(
      ("received", "accepted", "old", "future", "foreign", "decode_error", "socket_errors"), 0
    )

  def fileno(self) -> int:
    return self._sock.fileno()

  def subscribe(self) -> None:
    try:
      self._sock.sendto(SUBSCRIBE, self.server)
    except OSError:
      self.counts["socket_errors"] += 1
    self._last_sub = self.clock()

  def poll(self) -> Frame | None:
    """The newest frame received since the last call, or None."""
    if self.clock() - self._last_sub >= SUBSCRIBE_EVERY_S:
      self.subscribe()
    best = None
    for _ in range(256):
      try:
        n, src = self._sock.recvfrom_into(self._buf)
      except (BlockingIOError, InterruptedError):
        break
      except OSError:
        self.counts["socket_errors"] += 1
        continue
      self.counts["received"] += 1
      if src != self.server:
        self.counts["foreign"] += 1
        continue
      parsed = parse_frame(memoryview(self._buf)[:n])
      if isinstance(parsed, str):
        self.counts[parsed] = self.counts.get(parsed, 0) + 1
        continue
      seq, t_capture, _, jpeg = parsed
      if t_capture + self.clock_offset_s > self.clock() + FRAME_FUTURE_S:
        self.counts["future"] += 1
        continue
      if t_capture <= self._newest_t or (best is not None and t_capture <= best[1]):
        self.counts["old"] += 1
        continue
      if best is not None:
        self.counts["old"] += 1  # superseded within this burst
      best = (seq, t_capture, bytes(jpeg))
    if best is None:
      return None
    seq, t_capture, jpeg = best
    try:  # a header claiming more pixels than OpenCV's limit raises instead of returning None
      image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    except cv2.error:
      image = None
    if image is None:
      self.counts["decode_error"] += 1
      return None
    self._newest_t = t_capture
    self.counts["accepted"] += 1
    return Frame(image, t_capture + self.clock_offset_s, seq, self.clock())

  def close(self) -> None:
    self._sock.close()


LIVE_GIVE_UP_S = 2.0
"""How long a live camera may give no frame (each failed grab retried) before its reader stops
with an error: a one-off failed grab, common on USB cameras, had ended the camera for the rest
of the run, every later trial stopping on the lost marker with nothing said."""
CLOSE_WAIT_S = 2.0
"""How long ``ThreadedSource.close`` waits for its reading thread's current read."""


class ThreadedSource:
  """Reads a ``camera.FrameSource`` on a thread and keeps the newest frame for ``poll``.

  Frames are stamped with the clock when the thread got them: the sources' own timestamps are
  not in the controller's clock (a folder's are index / fps), so the time the camera took to
  deliver a frame is invisible here and adds to the real latency. ``fps`` paces sources that
  would otherwise be read as fast as possible (folders, video files); a live camera
  (``source.live``) is never paced, since a camera read slower than it delivers hands out the
  old frames its driver queued, each one later than the last.
  """

  def __init__(
    self,
    source: camera_lib.FrameSource,
    *,
    clock: Callable[[], float] = time.monotonic,
    fps: float | None = None,
  ):
    self.source = source
    self.clock = clock
    self.min_interval_s = 1.0 / fps if fps and not source.live else 0.0
    self._lock = threading.Lock()
    self._newest: Frame | None = None
    self._seq = 0
    self._stop = threading.Event()
    self.exhausted = False
    self.error: Exception | None = None
    """What ended the reading thread early (a camera that gave no frame for LIVE_GIVE_UP_S)."""
    self.failed_reads = 0
    """A live camera's grabs that gave no frame (each retried)."""
    self._ended = False  # the thread is done with the source (under _lock)
    self._close_on_end = False  # close() left the source to the thread (under _lock)
    self._thread = threading.Thread(target=self._run, name="camera", daemon=True)
    self._thread.start()

  def _run(self) -> None:
    try:
      self._read_frames()
    finally:
      with self._lock:
        self._ended, close = True, self._close_on_end
      if close:
        self.source.close()

  def _read_frames(self) -> None:
    live, failing_since = self.source.live, None
    try:
      while not self._stop.is_set():
        t0 = self.clock()
        try:
          image, _ = self.source.read()
          failure: Exception | None = None
        except camera_lib.SourceError as e:  # a RealSense timeout, say: a live camera retries
          if not live:
            raise
          image, failure = None, e
        if image is None and not live:  # a recording has ended
          self.exhausted = True
          return
        if image is None:  # a live camera's missed grab: retried, for up to LIVE_GIVE_UP_S
          self.failed_reads += 1
          failing_since = t0 if failing_since is None else failing_since
          if t0 - failing_since > LIVE_GIVE_UP_S:
            raise camera_lib.SourceError(
              f"{self.source.name}: no frame for {LIVE_GIVE_UP_S:g} s ({self.failed_reads} "
              f"failed reads{'; last: ' + str(failure) if failure else ''})"
            )
          self._stop.wait(0.005 / getattr(self.clock, "factor", 1.0))
          continue
        failing_since = None
        with self._lock:
          self._newest = Frame(image, self.clock(), self._seq, self.clock())
          self._seq += 1
        rest = self.min_interval_s - (self.clock() - t0)
        if rest > 0:
          self._stop.wait(rest / getattr(self.clock, "factor", 1.0))
    except Exception as e:  # a broken camera must surface as a stale marker, not a dead thread
      self.error = e
      self.exhausted = True

  def poll(self) -> Frame | None:
    with self._lock:
      frame, self._newest = self._newest, None
    return frame

  def close(self) -> None:
    """Stops the thread and closes the source; a read still hung after ``CLOSE_WAIT_S`` keeps
    it, and the thread closes it when that read returns (a device released under a read in
    progress, OpenCV's or the RealSense SDK's, is not safe)."""
    self._stop.set()
    self._thread.join(timeout=CLOSE_WAIT_S)
    with self._lock:
      ended = self._ended
      self._close_on_end = not ended
    if ended:
      self.source.close()


def open_camera(
  spec: str,
  *,
  clock: Callable[[], float] = time.monotonic,
  fps: float | None = None,
  size: tuple[int, int] | None = None,
  flag: str = "camera",
) -> UdpFrameSource | ThreadedSource:
  """``udp:HOST:PORT`` (the simulated robot's stream) or any ``camera.open_source`` spec;
  a bad or unresolvable address raises ValueError naming ``flag``. ``fps`` paces recordings
  (folders, video files) and sets a RealSense's stream rate; other live cameras and the UDP
  stream deliver at their own rate. ``size``: the calibration's (width, height), which the
  source is opened at and checked against (``camera.open_source``; not the UDP stream's, whose
  frames the estimator checks)."""
  if spec.startswith("udp:"):
    server = address_arg(spec[4:], flag)
    bind = bind_address(server, None, flag)
    try:
      return UdpFrameSource(server, clock=clock, bind=bind)
    except OSError as e:
      raise ValueError(f"{flag} {spec}: cannot bind {bind[0]} ({os_reason(e)})") from None
  options = {}
  if fps is not None and camera_lib.is_realsense(spec):
    if not float(fps).is_integer():
      raise ValueError(f"--camera-fps {fps:g}: a RealSense stream takes a whole number of fps")
    options["fps"] = int(fps)
  return ThreadedSource(camera_lib.open_source(spec, size=size, **options), clock=clock, fps=fps)


def parse_address(text: str) -> link.Address:
  """``HOST:PORT`` -> (host, port); raises ValueError naming the text."""
  host, sep, port = text.rpartition(":")
  if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
    raise ValueError(f"expected HOST:PORT, got {text!r}")
  return host, int(port)


def resolve_address(addr: link.Address, what: str) -> link.Address:
  """``addr`` with its host resolved to an IPv4 address, once, before any socket exists;
  raises ValueError naming ``what`` (the flag) and the host it could not resolve."""
  try:
    return link.resolve(addr)
  except (OSError, UnicodeError) as e:  # gaierror; UnicodeError: a label over 63 characters
    raise ValueError(f"{what}: cannot resolve host {addr[0]!r} ({os_reason(e)})") from None


def host_arg(host: str, flag: str = "--host") -> str:
  """A bind address flag's host, resolved ("" stays the wildcard, which getaddrinfo lacks)."""
  return resolve_address((host, 0), f"{flag} {host}")[0] if host else ""


def address_arg(text: str, flag: str) -> link.Address:
  """A ``HOST:PORT`` flag's value, parsed and resolved; raises ValueError naming the flag."""
  try:
    addr = parse_address(text)
  except ValueError as e:
    raise ValueError(f"{flag}: {e}") from None
  return resolve_address(addr, f"{flag} {text}")


def bind_address(peer: link.Address, text: str | None, what: str) -> link.Address:
  """Where a socket talking to ``peer`` binds: ``--bind`` HOST or HOST:PORT when given (port 0
  when none), else the interface this host routes to ``peer`` by (127.0.0.1 for a loopback
  peer), port 0. Raises ValueError naming the flag when it cannot be used."""
  if text:
    addr = parse_address(text) if ":" in text else (text, 0)
    return resolve_address(addr, f"--bind {text}")
  try:
    return link.local_address_for(peer), 0
  except OSError as e:
    raise ValueError(
      f"{what}: no route from this host to {peer[0]} ({os_reason(e)}); give --bind ADDRESS"
    ) from None


def os_reason(e: BaseException) -> str:
  """An OS error's text without the ``[Errno N]`` prefix (it names nothing the user can act on)."""
  return getattr(e, "strerror", None) or str(e)


# ---------------------------------------------------------------------------------------------
# Where the marker is: the estimator's geometry, as a JSON file.

MARKER_FORMAT = "regrasp_mjx.marker_setup"


@dataclasses.dataclass(frozen=True, kw_only=True)
class MarkerSetup:
  """What ``MarkerEstimator`` needs besides the intrinsics (see docs/DEPLOY.md, Frames): where
  the camera is in the palm frame, either fixed (``palm_from_camera``) or found in each frame
  from a reference marker fixed on the palm (``reference_*``, all three); exactly one of them."""

  palm_from_camera: tuple[tuple[float, ...], ...] | None = None
  """T_palm_cam, 4x4, mm: the camera is fixed to the hand."""
  marker_size_mm: float
  marker_id: int
  kind: str = "aruco"
  marker_offset_mm: tuple[float, float, float] = (0.0, 55.0, 30.0)
  """Marker pattern centre relative to the object's reference point, palm axes."""
  reference_marker_id: int | None = None
  """ArUco id of a marker fixed on the palm: the camera's pose is measured from it each frame
  (no extrinsic calibration; its rotation error is multiplied by its distance to the object's)."""
  reference_size_mm: float | None = None
  """The reference marker's pattern side, mm."""
  reference_T_palm_marker: tuple[tuple[float, ...], ...] | None = None
  """The reference pattern centre's pose in the palm frame, 4x4, mm."""

  def __post_init__(self):
    # A file is hand-edited JSON: a "50" or a null must be named here, not surface as a
    # TypeError deep inside the estimator.
    set_ = functools.partial(object.__setattr__, self)
    reference = (self.reference_marker_id, self.reference_size_mm, self.reference_T_palm_marker)
    if (self.palm_from_camera is None) == all(v is None for v in reference):
      raise ValueError(
        "give exactly one of palm_from_camera (a fixed camera) and reference_marker_id, "
        "reference_size_mm, reference_T_palm_marker (a marker on the palm)"
      )
    if self.palm_from_camera is not None:
      set_("palm_from_camera", _numbers(self.palm_from_camera, "palm_from_camera", (4, 4)))
    else:
      set_("reference_marker_id", _marker_id(self.reference_marker_id, "reference_marker_id"))
      set_("reference_size_mm", _size_mm(self.reference_size_mm, "reference_size_mm"))
      T = _numbers(self.reference_T_palm_marker, "reference_T_palm_marker", (4, 4))
      set_("reference_T_palm_marker", T)
    set_("marker_offset_mm", _numbers(self.marker_offset_mm, "marker_offset_mm", (3,)))
    set_("marker_size_mm", _size_mm(self.marker_size_mm, "marker_size_mm"))
    set_("marker_id", _marker_id(self.marker_id, "marker_id"))
    if self.kind not in ("aruco", "qr"):
      raise ValueError(f"kind must be 'aruco' or 'qr', got {self.kind!r}")

  def estimator(self, camera: CameraCalibration) -> MarkerEstimator:
    fixed = self.palm_from_camera is not None
    ref_T = self.reference_T_palm_marker
    return MarkerEstimator(
      camera,
      self.marker_size_mm,
      self.marker_id,
      self.kind,
      palm_from_camera=np.asarray(self.palm_from_camera, float) if fixed else None,
      reference_marker_id=self.reference_marker_id,
      reference_size_mm=self.reference_size_mm,
      reference_T_palm_marker=None if fixed else np.asarray(ref_T, float),
      marker_offset_mm=self.marker_offset_mm,
    )

  def to_json(self) -> dict:
    fields = {k: v for k, v in dataclasses.asdict(self).items() if v is not None}  # one mode's
    return {"format": MARKER_FORMAT, "format_version": 1, **fields}

  def save(self, path: str | os.PathLike) -> pathlib.Path:
    from regrasp_mjx.io import atomic_write_json

    return atomic_write_json(path, self.to_json())

  @classmethod
  def load(cls, path: str | os.PathLike) -> MarkerSetup:
    """Reads ``save``'s file; raises ValueError naming the file and the problem."""
    where = f"marker setup {path}"
    try:
      text = pathlib.Path(path).read_text()
    except UnicodeDecodeError as e:
      raise ValueError(f"{where}: not a text JSON file ({e.reason} at byte {e.start})") from e
    except OSError as e:
      raise ValueError(f"{where}: {e}") from e
    obj = io.parse_json(text, where)
    if not isinstance(obj, dict) or obj.get("format") != MARKER_FORMAT:
      raise ValueError(f"{where}: not a {MARKER_FORMAT} file")
    fields = dataclasses.fields(cls)
    missing = [f.name for f in fields if f.default is dataclasses.MISSING and f.name not in obj]
    if missing:
      raise ValueError(f"{where}: missing field {', '.join(missing)}")
    try:
      return cls(**{f.name: obj[f.name] for f in fields if f.name in obj})
    except ValueError as e:  # __post_init__ names the field and what it expected
      raise ValueError(f"{where}: {e}") from e

  @classmethod
  def from_scene(cls, scene: Any) -> MarkerSetup:
    """The geometry of a ``synthetic.HandScene`` (what the simulated robot renders): with its
    reference marker when it has one, else its camera's pose."""
    rows = lambda T: tuple(tuple(float(x) for x in row) for row in np.asarray(T))  # noqa: E731
    common = dict(
      marker_size_mm=float(scene.marker_size_mm),
      marker_id=int(scene.marker_id),
      kind=scene.marker_kind,
      marker_offset_mm=tuple(float(x) for x in scene.marker_offset_mm),
    )
    if scene.reference_marker_id is None:
      return cls(palm_from_camera=rows(scene.T_palm_cam()), **common)
    return cls(
      reference_marker_id=int(scene.reference_marker_id),
      reference_size_mm=float(scene.reference_size_mm),
      reference_T_palm_marker=rows(scene.reference_T_palm_marker),
      **common,
    )


def _size_mm(size: Any, name: str) -> float:
  if not (_is_number(size) and math.isfinite(size) and size > 0):
    raise ValueError(f"{name} must be a finite number > 0 (mm), got {size!r}")
  return float(size)


def _marker_id(mid: Any, name: str) -> int:
  whole = isinstance(mid, (int, np.integer)) or (_is_number(mid) and float(mid).is_integer())
  if not (_is_number(mid) and whole and 0 <= mid < 2**31):  # ints of any size: no float()
    raise ValueError(f"{name} must be an integer >= 0, got {mid!r}")
  return int(mid)


def _is_number(x: Any) -> bool:
  """A JSON number: int or float, not a bool (JSON's true is no size) and not a string."""
  return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def _numbers(value: Any, name: str, shape: tuple[int, ...]) -> tuple:
  """``value`` as nested tuples of finite floats of ``shape``; raises ValueError naming it."""
  items = value.tolist() if isinstance(value, np.ndarray) else value

  def fits(v: Any, dims: tuple[int, ...]) -> bool:
    if not dims:
      return _is_number(v) and math.isfinite(v)
    return isinstance(v, (list, tuple)) and len(v) == dims[0] and all(fits(x, dims[1:]) for x in v)

  def floats(v: Any) -> Any:
    return tuple(floats(x) for x in v) if isinstance(v, (list, tuple)) else float(v)

  if not fits(items, shape):
    size = " rows of ".join(str(n) for n in shape)
    raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")
  return floats(items)


# ---------------------------------------------------------------------------------------------
# A hand-built policy: for testing the loop without a trained one.

_OBS_NAMES = ["wrist_angle_rad", "object_pos_mm", "goal_pos_mm", "distance_mm"]
_OBS_UNITS = ["rad", "mm", "mm", "mm"]


def save_tilt_policy(
  path: str | os.PathLike,
  *,
  tilt_rad: float = 0.34,
  ramp_mm: float = 40.0,
  deadband_rad: float = 0.005,
  gain: float = 100.0,
) -> pathlib.Path:
  """Writes a 4-3-2-3 ReLU policy that steers the wrist to a tilt set by the goal error.

  With e = G_p - O_p the wanted wrist angle is w* = -clip(k e, -tilt, tilt), k = tilt / ramp_mm
  (a positive wrist angle slides the object towards -y), and the policy steps towards w*
  outside a dead band: action 2 when W_p > w* + db, 1 when W_p < w* - db, else 0. As ReLUs:
  h = relu(k e + tilt), relu(k e - tilt), relu(W_p + 1) (|W_p| < 1), so clip(k e) = h0 - h1 -
  tilt and d = W_p - w* = h2 - 1 + h0 - h1 - tilt; then z = relu(d - db), relu(-d - db) and
  logits (0, gain z1, gain z0), whose argmax is 0 (hold) when both are zero.
  """
  k = tilt_rad / ramp_mm
  c, db = tilt_rad, deadband_rad
  w0 = np.array([[0, 0, 1], [-k, -k, 0], [k, k, 0], [0, 0, 0]], np.float64)
  b0 = np.array([c, -c, 1.0])
  w1 = np.array([[1, -1], [-1, 1], [1, -1]], np.float64)
  b1 = np.array([-(1 + c + db), 1 + c - db])
  w2 = np.array([[0, 0, gain], [0, gain, 0]], np.float64)
  b2 = np.zeros(3)
  meta = {
    "obs_names": _OBS_NAMES,
    "obs_units": _OBS_UNITS,
    "actions": action_labels(0.01),
    "ctrl_dt_s": 0.02,
    "wrist_step_rad": 0.01,
    "algo": "hand-built tilt law",
    "config": {"tilt_rad": tilt_rad, "ramp_mm": ramp_mm, "deadband_rad": db, "gain": gain},
  }
  return save_policy(path, [(w0, b0), (w1, b1), (w2, b2)], np.zeros(4), np.ones(4), 0.0, meta)


# ---------------------------------------------------------------------------------------------
# The controller.


@dataclasses.dataclass(frozen=True, kw_only=True)
class ControllerConfig:
  """Timing, gains and trial phases of the controller. Times are clock (simulated) seconds."""

  ctrl_dt_s: float = 0.02
  """Control period (the policy's ``ctrl_dt_s``)."""
  kp: float = 0.1
  """PD proportional gain (the paper's 0.1)."""
  kd: float = 0.0
  """PD derivative gain in s (the paper gives none)."""
  ki: float = 2.0
  """PD integral gain in 1/s, applied once the target is fixed (grip and return phases; 0: the
  paper's P law throughout). The integral takes over the soft wrist servo's deflection under
  load, which the P law leaves as a 0.15-0.2 rad error, so the wrist holds its angle while the
  fingers close and gets back to its start (``pd.PDController``). Not during the approach: the
  policy's target is a ramp there, and an integral on the ramp's lag tilts the wrist further
  than the policy asked (an offline model of this loop, lead 0.3 s: 12/20 successes with the
  integral throughout, 20/20 from the grip on; docs/DEPLOY_LOOP.md)."""
  i_limit_rad: float = 0.1
  """Anti-windup: the integral term's contribution to a step is clamped to ±this."""
  max_rate_rad_s: float = 2.0
  """The PD command moves at most this fast, from tick to tick and from the measured angle
  (``pd.PDController``); it also bounds the servo sag the PD law can hold (rate x tick)."""
  hold_s: float = 0.1
  """Feedback or marker older than this: hold the last safe command (and do not step the policy)."""
  stop_s: float = 0.5
  """Feedback or marker older than this: latch STOP."""
  grip_radius_mm: float = 10.0
  """Grip once the estimate is this close to the goal (the paper's done condition)."""
  grip_lead_s: float = 0.0
  """0: grip on the estimate itself (the paper's rule). > 0: grip once the object is predicted
  to have reached the grip window (or passed it) this long from now, extrapolated with the
  estimated motion over the frame's measured age plus the lead. With the ``accel`` model the
  lead is the hand's time from the grip command to a clamped object (0.15 s for the simulated
  robot's fingers; 20/20 from 0.125 to 0.175 s at 30 fps / 30 ms); the ``velocity`` model,
  which leaves the acceleration out, needed 0.3 s there (docs/DEPLOY_LOOP.md). With the
  ``tilt`` model too it is the hand's time (0.15 s: 30/30 at 15 fps / 100 ms), and 0 grips
  on its position now. See also ``grip_lead_gain``."""
  grip_model: str = "velocity"
  """How the predictive grip extrapolates: ``velocity`` (constant velocity, the difference of
  the last two detections), ``accel`` (constant acceleration: velocity and acceleration at
  the newest detection fitted by least squares over the last ``fit_frames``; a decelerating
  object is extrapolated no further than where it would stop) or ``tilt`` (the rail's Coulomb
  slide driven by the wrist's measured angle, ``slide.SlideModel``: its friction fitted to the
  trial's detections, or ``slide_friction`` while they show the object at rest; the wrist held
  at its angle over the lead). ``tilt`` sees the object move before the camera does: from the
  wrist, whose feedback is milliseconds old where a frame is a frame period plus its latency."""
  fit_frames: int = 4
  """Detections the ``accel`` model's fit uses (at least 3; fewer recent ones: velocity only)."""
  slide_friction: float | None = None
  """The ``tilt`` model's prior friction coefficient: used while the trial's detections show the
  object at rest and allow it, so the model can grip before any frame has shown the object
  moving. None (the default): no grip before the detections show it moving; then its friction
  is fitted to them."""
  slide_learn: bool = False
  """Carry the friction a trial's detections pinned into the prior of the next trial that
  travels the same way, towards +y or -y (a trial that never showed the object moving can
  only raise it; ``Controller.slide_priors``). Off by default: with a friction that
  varies from trial to trial, the last object's friction, when lower, made the model grip
  objects that had not moved yet (2 of 30 at 15 fps / 100 ms, friction 0.2-0.4, 28/30 in all,
  with one prior for both directions; 30/30 with no prior; docs/DEPLOY_LOOP.md, "The
  detections' noise"). For one object turn it
  on: without a prior the model waits for a frame that shows the slide, and with a slower
  camera that frame comes too late (15 fps / 100 ms with blur and a rolling shutter: 16-17/30
  without, 29/30 with, the miss its first trial)."""
  slide_ratio_max: float = 1.0
  """The ``tilt`` model's largest static-over-sliding friction ratio, fitted per trial with
  the friction (``slide.ratio_grid``: 1 to this in steps of 0.05). 1 (the default): one
  friction for both, as MuJoCo's contact. An object that sticks above its sliding friction
  breaks away late and then jumps ahead; one friction cannot fit both, and the grip came late
  (static 1.25 x the sliding 0.3 on the simulated robot, ``simrobot --static-friction-ratio``:
  0/30 at 15 fps / 100 ms; docs/DEPLOY_LOOP.md, "Static above sliding friction")."""
  slide_ratio: float = 1.0
  """The prior's static over sliding friction (with ``slide_friction``, the static one); at most
  ``slide_ratio_max``."""
  slide_noise_mm: float = slide.NOISE_MM
  """The ``tilt`` model's detection noise, one standard deviation (its fit keeps the frictions
  within 9 noise variances of the best sum of squared residuals, so a frame must show the
  object 3 of them from rest to count as moving). 0.1 mm suits the simulated robot's camera
  (``slide.NOISE_MM``); ``python -m regrasp_mjx.deploy.slide LOG.csv`` estimates a camera's
  from a run's log."""
  grip_lead_gain: float = 0.0
  """Learn the lead from trial to trial (``adapt_lead``; 0: a fixed lead). After a trial that
  gripped and did not stop (or stopped on the marker with it last seen past the goal: it slid
  off the palm), the lead grows by this gain times the time the object's final position says
  the grip came late: how far it ended past the goal along its travel (negative: short of it)
  over its speed at the grip. In [0, 1]; needs ``grip_lead_s`` in [``GRIP_LEAD_MIN_S``,
  ``GRIP_LEAD_MAX_S``] (the first trial's lead). The lead that suits a hand is its time from
  the grip command to a clamped object (docs/DEPLOY_LOOP.md, "Constant acceleration")."""
  readout_s: float = 0.0
  """The camera's rolling-shutter readout, top row to bottom row: each detection is timed at
  its marker's row, ``t_capture + (row / (H - 1) - 0.5) * readout_s`` (``row`` the mean of the
  marker's corners, ``H`` the frame's height; the stamp is the middle row's, as simrobot's).
  0: a global shutter, every detection at its frame's stamp."""
  grip_s: float = 0.3
  """Hold the wrist this long after the grip command while the fingers close."""
  approach_timeout_s: float = 3.0
  """No grip by then: the trial fails and the wrist returns (the twin's 150 steps)."""
  return_tol_rad: float = 0.05
  """The return is done when the wrist is this close to its start angle."""
  return_timeout_s: float = 1.5
  """Give up waiting for the return after this long (the trial still counts; ``returned``
  says whether the wrist got back). With kp = 0.1 the P law settles short of the start under
  the wrist's gravity load (docs/DEPLOY_LOOP.md), so this timeout usually ends the trial."""
  stop_linger_s: float = 0.5
  """After a STOP latches, keep sending STOP this long before the trial ends."""
  reset_timeout_s: float = 3.0
  """Give up on a RESET that is not ACKed within this."""
  reset_retry_s: float = 0.1
  """Resend an unACKed RESET after this."""
  clock_offset_s: float | None = 0.0
  """Controller clock minus robot clock (receiver minus sender, as ``protocol.Receiver``
  takes it): 0 on one host; None: the receiver's estimate, which includes the smallest
  latency seen, so a constant latency then goes unseen (docs/PROTOCOL.md)."""

  def __post_init__(self):
    cmdline.check_fields(
      self,
      positive=(
        "ctrl_dt_s",
        "max_rate_rad_s",
        "hold_s",
        "stop_s",
        "grip_radius_mm",
        "grip_s",
        "approach_timeout_s",
        "return_tol_rad",
        "reset_timeout_s",
        "reset_retry_s",
        "slide_noise_mm",
      ),
      non_negative=(
        "kp",
        "kd",
        "ki",
        "i_limit_rad",
        "grip_lead_s",
        "grip_lead_gain",
        "readout_s",
        "return_timeout_s",
        "stop_linger_s",
      ),
    )
    if not self.hold_s < self.stop_s:
      raise ValueError(f"need hold_s < stop_s, got {self.hold_s}, {self.stop_s}")
    if self.clock_offset_s is not None and not math.isfinite(self.clock_offset_s):
      raise ValueError(f"clock_offset_s must be finite or None, got {self.clock_offset_s}")
    if self.grip_model not in GRIP_MODELS:
      raise ValueError(
        f"grip_model must be one of {', '.join(GRIP_MODELS)}, got {self.grip_model!r}"
      )
    r = self.slide_ratio_max
    if not (math.isfinite(r) and 1.0 <= r <= 3.0):
      raise ValueError(f"slide_ratio_max must be a finite number in [1, 3], got {r}")
    if not (math.isfinite(self.slide_ratio) and 1.0 <= self.slide_ratio <= r):
      raise ValueError(
        f"slide_ratio must be a finite number in [1, slide_ratio_max {r:g}], got {self.slide_ratio}"
      )
    mu = self.slide_friction
    if mu is not None and not (math.isfinite(mu) and 0 <= mu <= slide.MU_GRID[-1]):
      raise ValueError(f"slide_friction must be in [0, {slide.MU_GRID[-1]:g}] or None, got {mu}")
    if not (isinstance(self.fit_frames, int) and self.fit_frames >= 3):
      raise ValueError(f"fit_frames must be an integer >= 3, got {self.fit_frames!r}")
    if self.grip_lead_gain > 1:
      raise ValueError(f"grip_lead_gain must be in [0, 1], got {self.grip_lead_gain}")
    if self.grip_lead_gain > 0 and self.grip_lead_s == 0:
      raise ValueError(
        "grip_lead_gain needs a first lead, grip_lead_s > 0 (0 is the paper's rule, which has "
        f"no lead to learn), got grip_lead_gain {self.grip_lead_gain} with grip_lead_s 0"
      )
    if self.grip_lead_gain > 0 and not GRIP_LEAD_MIN_S <= self.grip_lead_s <= GRIP_LEAD_MAX_S:
      raise ValueError(
        f"grip_lead_s must be in {GRIP_LEAD_MIN_S}-{GRIP_LEAD_MAX_S} s to be learnt (the range "
        f"a learnt lead stays in), got {self.grip_lead_s} with grip_lead_gain {self.grip_lead_gain}"
      )


class Phase:
  APPROACH = "approach"
  GRIP = "grip"
  RETURN = "return"
  DONE = "done"
  STOPPED = "stopped"


@dataclasses.dataclass
class TrialSummary:
  """What a trial did, from the controller's point of view (its estimates, not the truth)."""

  trial: int
  goal_mm: float
  seed: int
  outcome: str
  """done (gripped and returned), timeout (no grip in time), stopped (STOP latched),
  no_reset (the robot did not ACK) or refused (the robot refused the RESET)."""
  success: bool
  """Gripped, not stopped, and the last estimate within the grip radius of the goal."""
  gripped: bool
  final_error_mm: float
  """|O_p - G_p| of the last estimate (NaN when none)."""
  overshoot_mm: float
  """How far the estimate went past the goal, in the direction of travel (>= 0)."""
  time_to_grip_s: float
  time_s: float
  ticks: int
  hold_ticks: int
  stop_ticks: int
  frames: int
  detected: int
  returned: bool = False
  """The wrist came back within ``return_tol_rad`` of its start angle."""
  final_wrist_rad: float = math.nan
  stop_reason: str = ""
  grip_lead_s: float = 0.0
  """The lead this trial gripped with (0: the paper's rule)."""
  final_offset_mm: float = math.nan
  """The last estimate past the goal along the direction of travel (negative: short of it)."""
  grip_speed_mm_s: float = math.nan
  """The object's speed along its travel at the grip, as the grip model extrapolated it."""
  slide_friction: float = math.nan
  """The ``tilt`` model's (static) friction at the trial's end: fitted to the detections up to
  half a lead after the grip command (NaN: another model, or the object not seen to move by
  then)."""
  slide_ratio: float = math.nan
  """Its static over its sliding friction (1 unless ``slide_ratio_max`` > 1; NaN as above)."""
  bad_frames: int = 0
  """Frames the marker estimator refused (a size other than the calibration's, say)."""
  frame_error: str = ""
  """Why, for the last of them ("" when none)."""
  camera_error: str = ""
  """What stopped the camera's reader, if it stopped ("" while it reads)."""
  missed: str = ""
  """Why frames the estimator read gave no position, most frequent first with their counts
  and the last such reason in full (``"pose off the rail 12 (last: pose off the rail (x 0.2
  mm, z -573.1 mm)), no marker 3"``; "" when none): a wrong calibration or marker setup shows
  here, not only as a lost marker."""

  def line(self) -> str:
    tg = f"grip at {self.time_to_grip_s:.2f} s" if self.gripped else "no grip"
    return (
      f"trial {self.trial}: {'success' if self.success else 'FAIL'} ({self.outcome}"
      f"{': ' + self.stop_reason if self.stop_reason else ''}) goal {self.goal_mm:+.1f} mm, "
      f"final error {self.final_error_mm:.1f} mm, overshoot {self.overshoot_mm:.1f} mm, {tg}, "
      f"{self.time_s:.2f} s, holds {self.hold_ticks}/{self.ticks} ticks, "
      f"marker {self.detected}/{self.frames} frames, "
      f"{'returned' if self.returned else 'not returned'} (wrist {self.final_wrist_rad:+.3f} rad)"
      + (f", lead {self.grip_lead_s:.3f} s" if self.grip_lead_s > 0 else "")
      + (f", friction {self.slide_friction:.3f}" if math.isfinite(self.slide_friction) else "")
      + (
        f" (static over sliding {self.slide_ratio:.2f})"
        if math.isfinite(self.slide_ratio) and self.slide_ratio != 1.0
        else ""
      )
      + (f", {self.bad_frames} frames refused: {self.frame_error}" if self.bad_frames else "")
      + (f", missed: {self.missed}" if self.missed else "")
      + (f", camera stopped: {self.camera_error}" if self.camera_error else "")
    )


def missed_reasons(missed: dict[str, tuple[int, str]], most: int = 3) -> str:
  """``TrialSummary.missed`` from reason (up to its measured values) -> (count, last full
  text), the most frequent first; the first's last text where it says more."""
  top = sorted(missed.items(), key=lambda kv: -kv[1][0])[:most]
  parts = [f"{key} {n}" for key, (n, _) in top]
  if top and top[0][1][1] != top[0][0]:
    parts[0] += f" (last: {top[0][1][1]})"
  return ", ".join(parts)


LOG_COLUMNS = (
  "trial",
  "tick",
  "t_s",
  "phase",
  "mode",
  "wrist_rad",
  "feedback_age_s",
  "marker_mm",
  "marker_vel_mm_s",
  "marker_acc_mm_s2",
  "marker_age_s",
  "slide_mm",
  "frames",
  "detected",
  "frame_latency_s",
  "goal_mm",
  "action",
  "policy_target_rad",
  "command_rad",
  "grip",
  "stop",
  "sent",
  "tick_s",
  "frame_s",
  "tick_cpu_s",
  "frame_cpu_s",
  "estimate_s",
  "policy_s",
  "feedback_accepted",
  "feedback_dropped",
)
"""Per tick: times in clock seconds since the trial began (``t_s``) and ages against the
tick's time; ``tick_s`` is the tick's own compute time and ``frame_s`` the decoding and
estimating of the frames that arrived since the previous tick (wall seconds); ``slide_mm`` is the
``tilt`` model's position at the tick (NaN: another model, or none fitted); ``*_cpu_s`` are
the same in this thread's CPU time, which excludes time the process spent descheduled."""


def command_ok(cmd: protocol.Command) -> bool:
  """The last check before a COMMAND leaves: finite, in range (what ``protocol`` accepts)."""
  return cmd.problem() is None


class _Marker(NamedTuple):
  pos_mm: float
  t_capture: float
  vel_mm_s: float
  """The difference of the last two detections over their capture times."""
  fit_vel_mm_s: float
  """Velocity at this detection, from ``fit_motion`` over the recent detections."""
  acc_mm_s2: float
  """Acceleration from the same fit (0 with fewer than three recent detections)."""


GRIP_MODELS = ("velocity", "accel", "tilt")
MAX_ACC_MM_S2 = 9810.0
"""|acceleration| the fit may report: gravity's (a rail slide is gravity less friction)."""


def fit_motion(t_s: Sequence[float], pos_mm: Sequence[float]) -> tuple[float, float]:
  """(velocity, acceleration) at the last of the samples, by least squares.

  Three or more samples: p(tau) = p0 + v tau + a tau^2 / 2 in tau = t - t_last, the
  acceleration clamped to +-``MAX_ACC_MM_S2``; two: their difference, acceleration 0; fewer:
  (0, 0). Samples must be in time order with distinct times.
  """
  n = len(t_s)
  if n < 2:
    return 0.0, 0.0
  if n == 2:
    return (pos_mm[1] - pos_mm[0]) / (t_s[1] - t_s[0]), 0.0
  tau = np.asarray(t_s, np.float64) - t_s[-1]
  a_mat = np.stack([np.ones(n), tau, 0.5 * tau * tau], axis=1)
  (_, v, a), *_ = np.linalg.lstsq(a_mat, np.asarray(pos_mm, np.float64), rcond=None)
  return float(v), float(np.clip(a, -MAX_ACC_MM_S2, MAX_ACC_MM_S2))


def detection_time(frame: Frame, est: Estimate, readout_s: float) -> float:
  """When the camera saw the marker of ``est`` in ``frame``: the frame's stamp (its middle row's
  time), moved to the marker's row for a rolling shutter of ``readout_s`` (top row to bottom
  row), whose rows are exposed one after another."""
  if readout_s <= 0 or est.corners_px is None:
    return frame.t_capture
  row = float(np.mean(est.corners_px[:, 1]))
  return frame.t_capture + (row / max(frame.image.shape[0] - 1, 1) - 0.5) * readout_s


def _until_stopped(v: float, a: float, horizon_s: float) -> float:
  """``horizon_s``, or sooner the time a decelerating object (``a`` against ``v``) takes to
  stop: it goes no further after."""
  return min(horizon_s, -v / a) if a * v < 0 else horizon_s


def speed_mm_s(mk: _Marker, horizon_s: float, model: str = "velocity") -> float:
  """The marker ``mk``'s velocity ``horizon_s`` after its capture, under ``model`` (the
  derivative of ``predict_mm``; 0 once a decelerating object has stopped)."""
  if model == "velocity":
    return mk.vel_mm_s
  v, a = mk.fit_vel_mm_s, mk.acc_mm_s2
  return v + a * _until_stopped(v, a, horizon_s)


GRIP_LEAD_MIN_S, GRIP_LEAD_MAX_S = 0.02, 1.5
"""The range ``adapt_lead`` keeps the lead in. The velocity rule under a 100 ms camera needs
about 1 s (its straight-line prediction falls behind an accelerating object), so the top is
well above a hand's closing time."""
GRIP_LEAD_STEP_S = 0.05
"""The most ``adapt_lead`` moves the lead after one trial."""
MIN_GRIP_SPEED_MM_S = 20.0
"""Slower at the grip and the final position tells nothing of the grip's timing."""


def adapt_lead(lead_s: float, offset_mm: float, speed_mm_s: float, gain: float) -> float:
  """The next trial's lead, from this trial's final position past the goal along the travel
  (``offset_mm``; negative: short of it) and the object's speed along it at the grip.

  Gripping dt earlier leaves the object about speed * dt further back, so the grip came
  ``offset_mm / speed_mm_s`` late and the lead grows by ``gain`` times that, at most
  ``GRIP_LEAD_STEP_S``, within [``GRIP_LEAD_MIN_S``, ``GRIP_LEAD_MAX_S``]. A non-finite input,
  or an object slower than ``MIN_GRIP_SPEED_MM_S`` at the grip, leaves the lead as it is.
  """
  if not (
    gain > 0
    and math.isfinite(offset_mm)
    and math.isfinite(speed_mm_s)
    and speed_mm_s >= MIN_GRIP_SPEED_MM_S
  ):
    return lead_s
  step = float(np.clip(gain * offset_mm / speed_mm_s, -GRIP_LEAD_STEP_S, GRIP_LEAD_STEP_S))
  return float(np.clip(lead_s + step, GRIP_LEAD_MIN_S, GRIP_LEAD_MAX_S))


def predict_mm(mk: _Marker, horizon_s: float, model: str = "velocity") -> float:
  """Where the marker ``mk`` will be ``horizon_s`` after its capture, under ``model``."""
  if model == "velocity":
    return mk.pos_mm + mk.vel_mm_s * horizon_s
  v, a = mk.fit_vel_mm_s, mk.acc_mm_s2
  h = _until_stopped(v, a, horizon_s)
  return mk.pos_mm + v * h + 0.5 * a * h * h


def check_policy(policy: NumpyPolicy) -> Callable[[float, float, float, float, float], np.ndarray]:
  """``policy``'s ``observation_fn``; ValueError unless the controller can run it: it observes
  only what the controller measures, and its actions are the controller's
  (``policy.action_labels``: 0 hold, 1 +step, 2 -step)."""
  obs = observation_fn(policy.metadata["obs_names"])
  step = float(policy.metadata["wrist_step_rad"])
  expected = action_labels(step)
  if policy.actions != expected:
    raise ValueError(
      f"the policy's actions are {policy.actions}, the controller's {expected} (wrist_step_rad "
      f"{step}); it cannot run this policy"
    )
  return obs


class _Feedback(NamedTuple):
  angle_rad: float
  vel_rad_s: float
  grip_state: float
  faults: int
  t_meas: float
  seq: int
  t_robot: float
  """The robot's send time on its own clock: the PD derivative's time base, which an updated
  clock-offset estimate (``t_meas`` = ``t_robot`` + offset) does not move."""


def observation_fn(
  obs_names: Sequence[str],
) -> Callable[[float, float, float, float, float], np.ndarray]:
  """Builds obs from (W_p, O_p, G_p, object velocity, wrist velocity) in the policy's order."""
  pick: dict[str, Callable[..., float]] = {
    "wrist_angle_rad": lambda w, o, g, ov, wv: w,
    "object_pos_mm": lambda w, o, g, ov, wv: o,
    "goal_pos_mm": lambda w, o, g, ov, wv: g,
    "distance_mm": lambda w, o, g, ov, wv: abs(o - g),
    "object_vel_mm_s": lambda w, o, g, ov, wv: ov,
    "wrist_vel_rad_s": lambda w, o, g, ov, wv: wv,
  }
  unknown = [n for n in obs_names if n not in pick]
  if unknown:
    raise ValueError(f"the policy observes {unknown}, which the controller cannot provide")
  fns = [pick[n] for n in obs_names]
  buf = np.empty(len(fns))

  def obs(w, o, g, ov, wv):
    for i, f in enumerate(fns):
      buf[i] = f(w, o, g, ov, wv)
    return buf

  return obs


class Controller:
  """Runs trials: ``run_trial(goal_mm, seed, trial)`` returns a ``TrialSummary``.

  ``link`` is a ``UdpEndpoint`` whose peer is the robot and whose receiver takes FEEDBACK and
  ACK; ``camera`` has ``poll() -> Frame | None`` (and ``fileno()`` when frames can be waited
  for, as with ``UdpFrameSource``: they are then processed as they arrive, not at the next
  tick). ``log`` receives one dict per tick (keys ``LOG_COLUMNS``).
  """

  def __init__(
    self,
    policy: NumpyPolicy,
    link_: link.UdpEndpoint,
    camera: Any,
    estimator: MarkerEstimator,
    cfg: ControllerConfig = ControllerConfig(),
    *,
    clock: ScaledClock | None = None,
    log: Callable[[dict], None] | None = None,
  ):
    self.policy, self.link, self.camera, self.estimator = policy, link_, camera, estimator
    self.cfg = cfg
    self.grip_lead_s = cfg.grip_lead_s
    """The lead the next trial grips with: ``cfg.grip_lead_s``, then learnt when
    ``cfg.grip_lead_gain`` > 0."""
    self.slide_priors = {d: (cfg.slide_friction, cfg.slide_ratio) for d in (1.0, -1.0)}
    """The ``tilt`` model's prior, (friction, static over sliding), for the next trial that
    travels towards +y (1.0) or -y (-1.0): ``cfg.slide_friction`` and ``cfg.slide_ratio``, then
    learnt with ``cfg.slide_learn`` from the trials that travelled that way. Apart, because a
    wrist whose zero is off level by ``o`` makes the friction seem tan(atan(mu) + o) one way and
    tan(atan(mu) - o) the other (0.366 and 0.234 for 0.3 at 0.06 rad on the simulated robot),
    and another way's prior would grip early or not help (docs/DEPLOY_LOOP.md, "A wrist whose
    zero is off level")."""
    self.slide = (
      slide.SlideModel(cfg.slide_noise_mm, ratios=slide.ratio_grid(cfg.slide_ratio_max))
      if cfg.grip_model == "tilt"
      else None
    )
    self._slide_until = math.inf  # detections captured after this are not fitted (the grip's)
    self.clock = clock or ScaledClock(1.0)
    self.log = log
    self.obs = check_policy(policy)
    self.wrist_step = float(policy.metadata["wrist_step_rad"])
    self.safety = self._new_safety()
    self.counts: dict[str, int] = dict.fromkeys(
      (
        "commands_sent",
        "commands_refused",
        "overruns",
        "frames",
        "detected",
        "bad_frames",
        "policy_errors",
      ),
      0,
    )
    self._fb: _Feedback | None = None
    self._marker: _Marker | None = None
    self._track: list[tuple[float, float]] = []  # recent detections (t_capture, pos), for the fit
    self._min_seq: int | None = None
    self._min_capture = -math.inf
    self._acks: list[tuple[protocol.Message, protocol.Ack]] = []
    self.frame_error = ""
    """Why the marker estimator refused the last frame it refused."""
    self._missed: dict[str, tuple[int, str]] = {}  # this trial's frames without a position
    # frames, detected, frame_s, estimate_s, latency, frame_cpu_s
    self._frame_stats = [0, 0, 0.0, 0.0, math.nan, 0.0]
    self._fd = camera.fileno() if hasattr(camera, "fileno") else None

  def _new_safety(self) -> pd.SafetyFilter:
    """A fresh filter per trial: its latched STOP and remembered angle belong to one trial."""
    cfg = self.cfg
    self.pd = pd.PDController(
      kp=cfg.kp,
      kd=cfg.kd,
      ki=cfg.ki,
      i_limit_rad=cfg.i_limit_rad,
      dt=cfg.ctrl_dt_s,
      max_rate_rad_s=cfg.max_rate_rad_s,
    )
    return pd.SafetyFilter(self.pd, pd.Watchdog(hold_s=cfg.hold_s, stop_s=cfg.stop_s))

  # -- inputs ----------------------------------------------------------------------------------

  def _offset(self) -> float:
    if self.cfg.clock_offset_s is not None:
      return self.cfg.clock_offset_s
    return self.link.receiver.offset_s or 0.0

  def _drain_link(self, timeout_s: float = 0.0) -> None:
    """Handles what the robot sent (waiting up to ``timeout_s`` clock seconds for it)."""
    for msg in self.link.recv(self.clock.wall(timeout_s)):
      body = msg.body
      if isinstance(body, protocol.Ack):
        self._acks.append((msg, body))
      elif isinstance(body, protocol.Feedback):
        # Feedback sent before the robot's ACK of this trial's RESET belongs to the last trial.
        if self._min_seq is not None and not protocol.seq_newer(msg.seq, self._min_seq):
          continue
        t_meas = msg.t_send + self._offset()
        # The wrist's history, until it covers the last detection the fit takes.
        if self.slide is not None and body.faults == 0 and self.slide.t_last <= self._slide_until:
          self.slide.add_tilt(t_meas, body.wrist_angle_rad)
        if self._fb is None or t_meas >= self._fb.t_meas:
          self._fb = _Feedback(
            body.wrist_angle_rad,
            body.wrist_velocity_rad_s,
            body.grip_state,
            int(body.faults),
            t_meas,
            msg.seq,
            msg.t_send,
          )

  def _process_frames(self) -> None:
    c0 = time.thread_time()
    try:
      self._process_frame()
    finally:
      self._frame_stats[5] += time.thread_time() - c0

  def _process_frame(self) -> None:
    t0 = time.perf_counter()
    frame = self.camera.poll()
    if frame is None:
      return
    st = self._frame_stats
    st[0] += 1
    self.counts["frames"] += 1
    if frame.t_capture < self._min_capture:
      st[2] += time.perf_counter() - t0
      return
    t1 = time.perf_counter()
    try:
      est = self.estimator.estimate(frame.image)
    except (ValueError, cv2.error) as e:  # a malformed frame (wrong size, dtype) is one missed
      self.counts["bad_frames"] += 1
      text = str(e).strip()  # OpenCV's errors are several lines: the last says what failed
      self.frame_error = text.splitlines()[-1] if text else type(e).__name__
      st[2] += time.perf_counter() - t0
      return
    t2 = time.perf_counter()
    st[2] += t2 - t0
    st[3] += t2 - t1
    st[4] = self.clock() - frame.t_capture
    pos = est.position_mm
    if not (est.detected and pos is not None and math.isfinite(pos) and abs(pos) < 1000.0):
      why = est.reason or ("position out of range" if est.detected else "no marker")
      count, _ = self._missed.get(key := why.split(" (", 1)[0], (0, ""))
      self._missed[key] = (count + 1, why)
    else:
      st[1] += 1
      self.counts["detected"] += 1
      # The recent detections: the last fit_frames, none more than 4 hold times older than the
      # one before it (frames arrive in capture order: older ones are dropped). The two newest
      # give the velocity, all of them the fit.
      track = self._track
      t_seen = detection_time(frame, est, self.cfg.readout_s)
      if track and not 0 < t_seen - track[-1][0] <= 4 * self.cfg.hold_s:
        track.clear()
      track.append((t_seen, pos))
      del track[: -self.cfg.fit_frames]
      ts, ps = [t for t, _ in track], [q for _, q in track]
      vel = fit_motion(ts[-2:], ps[-2:])[0]
      fv, acc = fit_motion(ts, ps)
      self._marker = _Marker(pos, t_seen, vel, fv, acc)
      if self.slide is not None and t_seen <= self._slide_until:
        self.slide.add_detection(t_seen, pos)

  def _wait_until(self, t: float) -> None:
    """Sleeps until clock time ``t``, processing camera frames as they arrive."""
    while True:
      rest = t - self.clock()
      if rest <= 0:
        return
      if self._fd is None:  # a camera read on a thread: its newest frame, 5 ms after at most
        self._process_frames()
        rest = t - self.clock()
        if rest > 0:
          self.clock.sleep(min(rest, 0.005 * self.clock.factor))
        continue
      ready, _, _ = select.select([self._fd], [], [], self.clock.wall(rest))
      if ready:
        self._process_frames()
      else:
        self.camera.poll()  # renews the subscription

  # -- RESET -----------------------------------------------------------------------------------

  def reset_robot(
    self, goal_mm: float, seed: int, object_mm: float = 0.0
  ) -> tuple[str, protocol.Message | None]:
    """RESET until ACKed; returns ("ok" | "refused" | "no_reset", the ACK message)."""
    cfg = self.cfg
    deadline = self.clock() + cfg.reset_timeout_s
    sent: set[int] = set()
    self._acks.clear()
    while self.clock() < deadline:
      sent.add(self.link.sender.next_seq)
      self.link.send(protocol.Reset(goal_mm, object_mm, seed))
      retry = min(self.clock() + cfg.reset_retry_s, deadline)
      while self.clock() < retry:
        self._drain_link(retry - self.clock())
        for msg, ack in self._acks:
          if ack.acked_type is protocol.MsgType.RESET and ack.acked_seq in sent:
            return ("ok" if ack.status is protocol.AckStatus.OK else "refused"), msg
    return "no_reset", None

  # -- one trial -------------------------------------------------------------------------------

  def run_trial(self, goal_mm: float, seed: int = 0, trial: int = 0) -> TrialSummary:
    cfg, clock = self.cfg, self.clock
    status, ack = self.reset_robot(goal_mm, seed)
    t_start = clock()
    if status != "ok":
      return TrialSummary(
        trial, goal_mm, seed, status, False, False, math.nan, 0.0, math.nan, 0.0, 0, 0, 0, 0, 0
      )
    # Everything the robot measured before its ACK describes the previous trial.
    self._min_seq = ack.seq
    self._min_capture = ack.t_send + self._offset()
    self._fb, self._marker = None, None
    self._track.clear()
    if self.slide is not None:
      self.slide.reset()
    self._slide_until = math.inf
    mu_fit: int | None = None
    self.estimator.reset()
    self.safety = self._new_safety()
    self.safety.reset(t_start)
    self._frame_stats = [0, 0, 0.0, 0.0, math.nan, 0.0]
    bad_frames0 = self.counts["bad_frames"]
    self._missed = {}

    phase, target, grip = Phase.APPROACH, math.nan, 0.0
    start_rad: float | None = None
    t_grip = t_phase = math.nan
    direction = math.nan
    overshoot, last_pos = 0.0, math.nan
    lead, v_grip = self.grip_lead_s, math.nan
    ticks = holds = stops = frames = detected = 0
    stop_reason = ""
    returned = False
    t_next = clock()
    while True:
      if self._fd is None:  # frames polled at the tick, counted in frame_s, not tick_s
        self._process_frames()
      now = clock()
      w0, c0 = time.perf_counter(), time.thread_time()
      self._drain_link()
      fb, mk = self._fb, self._marker
      angle = fb.angle_rad if fb is not None else math.nan
      t_fb = fb.t_meas if fb is not None else None
      t_mk = mk.t_capture if mk is not None else None
      fb_age = now - t_fb if t_fb is not None else math.inf
      mk_age = now - t_mk if t_mk is not None else math.inf
      fresh_fb = fb_age <= cfg.hold_s and fb is not None and fb.faults == 0
      fresh = fresh_fb and mk_age <= cfg.hold_s
      if start_rad is None and fresh_fb:
        start_rad = float(np.clip(angle, -self.pd.limit_rad, self.pd.limit_rad))
        target = start_rad
      if mk is not None:
        last_pos = mk.pos_mm
        if math.isnan(direction):
          direction = 1.0 if goal_mm >= mk.pos_mm else -1.0
        overshoot = max(overshoot, direction * (mk.pos_mm - goal_mm))

      slide_mm = slide_v = math.nan
      if self.slide is not None and fb is not None and phase == Phase.APPROACH:
        prior = self.slide_priors.get(direction, (None, 1.0))  # none before a marker
        mu_fit = self.slide.fit(*prior)
        angle_now = angle + fb.vel_rad_s * (now - fb.t_meas)  # the wrist since its feedback
        if mu_fit is not None:
          slide_mm, slide_v = self.slide.predict(mu_fit, now, angle_now, now)

      action, t_pol = -1, 0.0
      if self.safety.mode is pd.Mode.STOP and phase != Phase.STOPPED:
        phase, t_phase = Phase.STOPPED, now
        stop_reason = self.safety.watchdog.stop_reason or ""
      elif phase == Phase.APPROACH:
        if fresh and start_rad is not None:
          if cfg.grip_model == "tilt":
            # The model is continuous and its error small (within 2 mm in the loop test), so
            # it aims at the goal itself, not the window's near edge: the prediction half a
            # tick on (the grip comes at the tick nearest the crossing), the wrist held over
            # the lead.
            if mu_fit is None:
              reached = False
            else:
              ahead = lead + 0.5 * cfg.ctrl_dt_s  # on from the tick's own prediction
              mu, mu_slide = float(self.slide.mus[mu_fit]), float(self.slide.mus_slide[mu_fit])
              predicted = slide.advance(slide_mm, slide_v, angle_now, ahead, mu, mu_slide)[0]
              reached = direction * (predicted - goal_mm) >= 0.0
          elif lead > 0:
            # Reached or passed: a fast object's prediction can jump over the 20 mm window
            # between two frames, and waiting would only grip further past the goal.
            predicted = predict_mm(mk, now - mk.t_capture + lead, cfg.grip_model)
            reached = direction * (predicted - goal_mm) >= -cfg.grip_radius_mm
          else:
            reached = abs(mk.pos_mm - goal_mm) <= cfg.grip_radius_mm
          if reached:
            phase, grip, t_grip, t_phase = Phase.GRIP, 1.0, now, now
            if cfg.grip_model == "tilt":
              v_grip = direction * slide_v
              # The object slides free until the fingers reach it, a lead's time at most:
              # detections from half of that on are not fitted.
              self._slide_until = now + 0.5 * lead
            else:
              v_grip = direction * speed_mm_s(mk, now - mk.t_capture, cfg.grip_model)
            target = float(np.clip(angle, -self.pd.limit_rad, self.pd.limit_rad))
          else:
            p0 = time.perf_counter()
            try:
              obs = self.obs(angle, mk.pos_mm, goal_mm, mk.vel_mm_s, fb.vel_rad_s)
              action = int(self.policy.act(obs))
            except ValueError:  # a non-finite observation: hold the target this tick
              self.counts["policy_errors"] += 1
            t_pol = time.perf_counter() - p0
            if action in (0, 1, 2):
              sign = (0.0, 1.0, -1.0)[action]
              target = float(np.clip(target + sign * self.wrist_step, -0.88, 0.88))
        if phase == Phase.APPROACH and now - t_start > cfg.approach_timeout_s:
          phase, t_phase = Phase.RETURN, now
          target = start_rad if start_rad is not None else target
      elif phase == Phase.GRIP and now - t_phase >= cfg.grip_s:
        phase, t_phase, target = Phase.RETURN, now, start_rad
      elif phase == Phase.RETURN:
        returned = (
          fresh_fb and start_rad is not None and abs(angle - start_rad) <= cfg.return_tol_rad
        )
        if returned or now - t_phase > cfg.return_timeout_s:
          phase = Phase.DONE

      self.pd.ki = cfg.ki if phase in (Phase.GRIP, Phase.RETURN) else 0.0
      safe = self.safety.step(
        now,
        target_rad=target,
        grip=grip,
        angle_rad=angle,
        t_feedback=t_fb,
        t_angle=fb.t_robot if fb is not None else None,
        t_marker=t_mk,
        fault=fb is not None and fb.faults != 0,
      )
      cmd = safe.to_command()
      sent = False
      if cmd is not None:
        if command_ok(cmd):
          sent = self.link.send(cmd)
          self.counts["commands_sent"] += sent
        else:  # unreachable through SafetyFilter; kept so that nothing else can slip through
          self.counts["commands_refused"] += 1
      ticks += 1
      holds += safe.mode is pd.Mode.HOLD
      stops += safe.mode is pd.Mode.STOP
      st = self._frame_stats
      frames += st[0]
      detected += st[1]
      if self.log is not None:
        self.log(
          {
            "trial": trial,
            "tick": ticks,
            "t_s": now - t_start,
            "phase": phase,
            "mode": safe.mode.value,
            "wrist_rad": angle,
            "feedback_age_s": fb_age,
            "marker_mm": mk.pos_mm if mk is not None else math.nan,
            "marker_vel_mm_s": mk.vel_mm_s if mk is not None else math.nan,
            "marker_acc_mm_s2": mk.acc_mm_s2 if mk is not None else math.nan,
            "marker_age_s": mk_age,
            "slide_mm": slide_mm,
            "frames": st[0],
            "detected": st[1],
            "frame_latency_s": st[4],
            "goal_mm": goal_mm,
            "action": action,
            "policy_target_rad": target,
            "command_rad": cmd.wrist_target_rad if cmd is not None else math.nan,
            "grip": cmd.grip if cmd is not None else math.nan,
            "stop": int(cmd.stop) if cmd is not None else 0,
            "sent": int(sent),
            "tick_s": time.perf_counter() - w0,
            "frame_s": st[2],
            "tick_cpu_s": time.thread_time() - c0,
            "frame_cpu_s": st[5],
            "estimate_s": st[3],
            "policy_s": t_pol,
            "feedback_accepted": self.link.receiver.counts["accepted"],
            "feedback_dropped": self.link.receiver.dropped,
          }
        )
      self._frame_stats = [0, 0, 0.0, 0.0, math.nan, 0.0]
      if phase == Phase.DONE or (phase == Phase.STOPPED and now - t_phase >= cfg.stop_linger_s):
        break
      t_next += cfg.ctrl_dt_s
      if clock() > t_next + cfg.ctrl_dt_s:  # fell more than a period behind: skip, do not burst
        self.counts["overruns"] += 1
        t_next = clock()
      self._wait_until(t_next)

    stopped = phase == Phase.STOPPED
    offset = direction * (last_pos - goal_mm)  # NaN without a marker
    final = abs(offset)
    gripped = not math.isnan(t_grip)
    outcome = "stopped" if stopped else ("done" if gripped else "timeout")
    # An object lost from view after the grip, last seen past the goal, slid off the palm: the
    # grip came later than its last estimate tells (a lower bound on the offset), so it still
    # says "later". Any other stop says nothing of the grip's timing.
    slid_off = stopped and stop_reason == "marker" and offset > 0
    if gripped and (not stopped or slid_off):
      self.grip_lead_s = adapt_lead(lead, offset, v_grip, cfg.grip_lead_gain)
    i_mu = self.slide.identified_index() if self.slide is not None else None
    mu = None if i_mu is None else float(self.slide.mus[i_mu])
    ratio = math.nan if i_mu is None else float(self.slide.ratio[i_mu])
    if self.slide is not None and cfg.slide_learn and direction in self.slide_priors:
      # What the detections up to the grip said: the friction, or (seen only at rest) a lower
      # bound, which raises a prior the object stuck beyond; for this direction of travel.
      prior, prior_ratio = self.slide_priors[direction]
      if mu is not None:
        self.slide_priors[direction] = (mu, ratio)
      elif prior is not None and self.slide.n:
        self.slide_priors[direction] = (max(prior, self.slide.lower_bound()), prior_ratio)
    return TrialSummary(
      trial=trial,
      goal_mm=goal_mm,
      seed=seed,
      outcome=outcome,
      success=gripped and not stopped and final <= cfg.grip_radius_mm,
      gripped=gripped,
      final_error_mm=final,
      overshoot_mm=overshoot,
      time_to_grip_s=t_grip - t_start if gripped else math.nan,
      time_s=clock() - t_start,
      ticks=ticks,
      hold_ticks=holds,
      stop_ticks=stops,
      frames=frames,
      detected=detected,
      returned=returned,
      final_wrist_rad=angle,
      stop_reason=stop_reason,
      grip_lead_s=lead,
      final_offset_mm=offset,
      grip_speed_mm_s=v_grip,
      slide_friction=math.nan if mu is None else mu,
      slide_ratio=ratio,
      bad_frames=self.counts["bad_frames"] - bad_frames0,
      frame_error=self.frame_error if self.counts["bad_frames"] > bad_frames0 else "",
      missed=missed_reasons(self._missed),
      camera_error=str(getattr(self.camera, "error", None) or ""),
    )


# ---------------------------------------------------------------------------------------------
# CLI.


class CsvLog:
  """Writes ``LOG_COLUMNS`` rows; floats with 6 significant digits."""

  def __init__(self, path: str | os.PathLike):
    self._f = io.open_log(path)  # closed by close()
    self._w = csv.DictWriter(self._f, LOG_COLUMNS)
    self._w.writeheader()

  def __call__(self, row: dict) -> None:
    self._w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})

  def flush(self) -> None:
    self._f.flush()

  def close(self) -> None:
    self._f.close()


def random_goals(n: int, seed: int, lo: float = 30.0, hi: float = 50.0) -> list[float]:
  """``n`` goals uniform in [-hi, -lo] U [lo, hi] mm (the twin's goal distribution)."""
  rng = np.random.default_rng(seed)
  side = np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0)
  return [float(g) for g in side * rng.uniform(lo, hi, size=n)]


SEED_STRIDE = 100003
"""Trial i of a run with ``--seed S`` asks the robot for seed ``S * SEED_STRIDE + i`` (a u64)."""
MAX_TRIALS = 1_000_000
"""The most trials one run takes (over 5 days of robot time at 0.5 s a trial)."""


CONTROLLER_FLAGS = {
  **{f: f for f in ("kp", "kd", "ki", "hold_s", "stop_s", "grip_lead_s", "grip_model")},
  **{f: f for f in ("fit_frames", "grip_s", "approach_timeout_s", "return_timeout_s")},
  **{f: f for f in ("slide_friction", "slide_noise_mm", "slide_learn", "slide_ratio_max")},
  "slide_ratio": "slide_ratio",
  "grip_lead_gain": "grip_lead_gain",
  "readout_s": "readout_s",
  "return_tol_rad": "return_tol_rad",
  "i_limit_rad": "i_limit",
  "max_rate_rad_s": "max_rate",
}
"""ControllerConfig field -> the argparse dest of the flag that sets it (``--i-limit``: i_limit)."""


def clock_offset_arg(text: str) -> float | None:
  """``--clock-offset-s``: a finite number of seconds, or ``auto`` (None: the receiver's
  estimate). Checked while parsing, as a flag's error, before any file is read."""
  if text == "auto":
    return None
  try:
    v = float(text)
  except ValueError:
    v = math.nan
  if not math.isfinite(v):
    raise argparse.ArgumentTypeError(f"expected a finite number of seconds or 'auto', got {text!r}")
  return v


def goals_arg(text: str) -> list[float]:
  """``--goals``: comma-separated finite goals within the rail, in mm."""
  try:
    goals = [float(g) for g in text.split(",")]
  except ValueError:
    raise ValueError(
      f"--goals expects comma-separated numbers in mm (e.g. -40,35.5), got {text!r}"
    ) from None
  bad = [g for g in goals if not (math.isfinite(g) and abs(g) <= protocol.RAIL_LIMIT_MM)]
  if bad:
    raise ValueError(f"--goals must be finite and within ±{protocol.RAIL_LIMIT_MM} mm: {bad}")
  return goals


def _impairments(args) -> link.Impairments | None:
  imp = link.Impairments(
    loss=args.loss,
    duplicate=args.duplicate,
    reorder=args.reorder,
    corrupt=args.corrupt,
    truncate=args.truncate,
  )
  return None if imp == link.Impairments() else imp


def add_impairment_args(p: argparse.ArgumentParser) -> None:
  """--loss --duplicate --reorder --corrupt --truncate (probabilities on this side's sends)."""
  for name in ("loss", "duplicate", "reorder", "corrupt", "truncate"):
    p.add_argument(
      f"--{name}", type=float, default=0.0, help=f"{name} probability of each datagram sent"
    )
  p.add_argument("--impair-seed", type=int, default=0, help="seed of the impairments")


def add_slide_args(p: argparse.ArgumentParser, d: ControllerConfig) -> None:
  """--slide-friction --slide-ratio --slide-noise-mm --slide-ratio-max --slide-learn (the tilt
  model's; defaults from ``d``)."""
  p.add_argument(
    "--slide-friction",
    type=float,
    default=d.slide_friction,
    help="the tilt model's prior friction coefficient, used while the detections show the "
    "object at rest (default: none, no grip before they show it moving)",
  )
  p.add_argument(
    "--slide-noise-mm",
    type=float,
    default=d.slide_noise_mm,
    help="the tilt model's detection noise, one standard deviation",
  )
  p.add_argument(
    "--slide-ratio",
    type=float,
    default=d.slide_ratio,
    help="the prior's static over sliding friction (with --slide-friction, the static one; "
    "at most --slide-ratio-max)",
  )
  p.add_argument(
    "--slide-ratio-max",
    type=float,
    default=d.slide_ratio_max,
    help="the tilt model's largest static-over-sliding friction ratio, fitted per trial "
    "(1-3; default 1: one friction)",
  )
  p.add_argument(
    "--slide-learn",
    action="store_true",
    help="carry each trial's fitted friction into the prior of the next trial that travels "
    "the same way (--slide-friction the first's): the tilt model may then grip before the "
    "frames show the object moving",
  )


def build_parser() -> argparse.ArgumentParser:
  from regrasp_mjx.cmdline import Parser  # usage errors as one line

  p = Parser(prog="python -m regrasp_mjx.deploy.run", description=__doc__.split("\n")[0])
  p.add_argument("--policy", required=True, help="exported policy .npz")
  p.add_argument("--robot", required=True, help="HOST:PORT of the robot (or simrobot)")
  p.add_argument(
    "--bind",
    help="local HOST or HOST:PORT of the robot link (default: the interface that reaches "
    "--robot, 127.0.0.1 for a robot on this host; port 0: any free one)",
  )
  p.add_argument("--camera", required=True, help="udp:HOST:PORT or a camera.open_source spec")
  p.add_argument("--calibration", required=True, help="camera.json (intrinsics)")
  p.add_argument(
    "--marker",
    help="marker setup JSON (simrobot --write-setup writes one); required with a camera, "
    "default with a udp: camera the simulated robot's scene",
  )
  p.add_argument("--trials", type=int, default=1)
  p.add_argument("--goals", help="comma-separated goals in mm (default: random, seeded)")
  p.add_argument("--seed", type=int, default=0, help="seed of the goals and the robot's trials")
  p.add_argument("--log", help="CSV of every control tick")
  p.add_argument("--summary", help="JSON lines, one per trial")
  d = ControllerConfig()
  p.add_argument("--kp", type=float, default=d.kp)
  p.add_argument("--kd", type=float, default=d.kd)
  p.add_argument("--ki", type=float, default=d.ki, help="PD integral gain, 1/s (0: off)")
  p.add_argument("--i-limit", type=float, default=d.i_limit_rad, help="integral clamp, rad")
  p.add_argument("--max-rate", type=float, default=d.max_rate_rad_s, help="rad/s")
  p.add_argument("--hold-s", type=float, default=d.hold_s)
  p.add_argument("--stop-s", type=float, default=d.stop_s)
  p.add_argument(
    "--grip-lead-s",
    type=float,
    default=d.grip_lead_s,
    help="grip on the position predicted this far ahead (0: on the estimate, the paper's rule)",
  )
  p.add_argument(
    "--grip-model",
    choices=GRIP_MODELS,
    default=d.grip_model,
    help="the lead's extrapolation: constant velocity (two detections), constant "
    "acceleration (least squares over --fit-frames detections) or tilt (the rail's Coulomb "
    "slide from the wrist's measured angle, its friction fitted to the detections)",
  )
  p.add_argument("--fit-frames", type=int, default=d.fit_frames, help="the accel model's window")
  add_slide_args(p, d)
  p.add_argument(
    "--grip-lead-gain",
    type=float,
    default=d.grip_lead_gain,
    help="learn the lead from trial to trial, from where each gripped object ended (0: a fixed "
    "lead; at most 1; needs --grip-lead-s > 0, the first trial's lead)",
  )
  p.add_argument(
    "--readout-s",
    type=float,
    default=d.readout_s,
    help="the camera's rolling-shutter readout, top row to bottom (0: a global shutter); each "
    "detection is timed at its marker's row",
  )
  p.add_argument("--grip-s", type=float, default=d.grip_s)
  p.add_argument("--approach-timeout-s", type=float, default=d.approach_timeout_s)
  p.add_argument("--return-timeout-s", type=float, default=d.return_timeout_s)
  p.add_argument("--return-tol-rad", type=float, default=d.return_tol_rad)
  p.add_argument(
    "--clock-offset-s",
    type=clock_offset_arg,
    default=0.0,
    help="controller minus robot clock, s: 0 on one host (default), 'auto' to estimate it",
  )
  p.add_argument("--realtime-factor", type=float, default=1.0, help="must match the robot's")
  p.add_argument(
    "--camera-fps",
    type=float,
    default=30.0,
    help="frames a second read from a folder or video file --camera, and a realsense camera's "
    "stream rate (other live cameras and udp: streams deliver at their own rate)",
  )
  p.add_argument(
    "--reset-after-stop",
    action="store_true",
    help="after a STOP, reset the latch and go on with the next trial (default: end the run)",
  )
  add_impairment_args(p)
  return p


def main(argv: Sequence[str] | None = None) -> int:
  args = build_parser().parse_args(argv)
  cv2.setNumThreads(1)
  # Everything that can fail on the user's input (files, flags, host names, sockets) happens in
  # the try; what it opened is closed by `opened` whether the trials run or the input fails.
  opened = contextlib.ExitStack()
  try:
    if not 1 <= args.trials <= MAX_TRIALS:  # first: random_goals would fail in numpy's words
      raise ValueError(f"--trials must be in [1, {MAX_TRIALS:,}], got {args.trials}")
    if not 0 <= args.seed <= ((1 << 64) - args.trials) // SEED_STRIDE:
      raise ValueError(
        f"--seed must be an integer in [0, {((1 << 64) - args.trials) // SEED_STRIDE}] (trial "
        f"seeds --seed * {SEED_STRIDE} + i are u64), got {args.seed}"
      )
    if not (math.isfinite(args.camera_fps) and args.camera_fps > 0):
      raise ValueError(f"--camera-fps must be finite and > 0, got {args.camera_fps}")
    goals = goals_arg(args.goals) if args.goals else random_goals(args.trials, args.seed)
    if len(goals) < args.trials:
      raise ValueError(f"--goals lists {len(goals)} goals for {args.trials} trials")
    clock = ScaledClock(args.realtime_factor)
    for flag, out in (("--log", args.log), ("--summary", args.summary)):
      if out:
        cmdline.check_output(out, flag, "a file")  # the folders above are made when it opens
    policy = load_policy(args.policy)
    try:
      check_policy(policy)
    except ValueError as e:
      raise ValueError(f"policy {args.policy}: {e}") from None
    if not args.marker and not args.camera.startswith("udp:"):
      raise ValueError(
        f"--camera {args.camera} needs --marker: without it the marker setup is the simulated "
        "robot's scene (its camera's pose, marker id 7), which fits only its udp: stream"
      )
    calib = CameraCalibration.load(args.calibration)
    if args.marker:
      setup = MarkerSetup.load(args.marker)
    else:
      from regrasp_mjx.deploy.synthetic import HandScene

      setup = MarkerSetup.from_scene(HandScene())
    offset = args.clock_offset_s
    try:
      cfg = ControllerConfig(
        ctrl_dt_s=float(policy.metadata["ctrl_dt_s"]),
        clock_offset_s=offset,
        **{field: getattr(args, dest) for field, dest in CONTROLLER_FLAGS.items()},
      )
    except ValueError as e:  # its message starts with the field; lead with the flag
      dest = CONTROLLER_FLAGS.get(str(e).split(" ", 1)[0])
      raise ValueError(f"--{dest.replace('_', '-')}: {e}" if dest else str(e)) from None
    robot = address_arg(args.robot, "--robot")
    bind = bind_address(robot, args.bind, f"--robot {args.robot}")
    try:
      estimator = setup.estimator(calib)
    except ValueError as e:  # the setup's fields against what the estimator can detect
      raise ValueError(f"marker setup {args.marker or '(the simulated scene)'}: {e}") from None
    imp = _impairments(args)
    wrap = None if imp is None else (lambda s: link.LossySocket(s, imp, args.impair_seed, clock))
    receiver = protocol.Receiver(
      cfg.hold_s,
      types=[protocol.MsgType.FEEDBACK, protocol.MsgType.ACK],
      clock_offset_s=offset,
      clock=clock,
    )
    try:
      ep = opened.enter_context(
        link.UdpEndpoint(bind, peer=robot, receiver=receiver, wrap=wrap, clock=clock)
      )
    except OSError as e:  # EADDRNOTAVAIL (not this host's address), EADDRINUSE (a taken port)
      where = f"--bind {args.bind}" if args.bind else f"--robot {args.robot} (from {bind[0]})"
      raise ValueError(f"{where}: cannot bind ({os_reason(e)})") from None
    cam = open_camera(
      args.camera, clock=clock, fps=args.camera_fps, size=calib.image_size, flag="--camera"
    )
    opened.callback(cam.close)
    if isinstance(cam, UdpFrameSource) and offset is not None:
      cam.clock_offset_s = offset
    # Last: a run refused above leaves no empty log behind.
    log = CsvLog(args.log) if args.log else None
    if log is not None:
      opened.callback(log.close)
    summary = io.open_log(args.summary) if args.summary else None
    if summary is not None:
      opened.callback(summary.close)
  except (ValueError, OSError) as e:
    opened.close()
    print(f"error: {e}", file=sys.stderr)
    return 2

  code = 0
  with opened:
    ctrl = Controller(policy, ep, cam, estimator, cfg, clock=clock, log=log)
    results = []
    for i in range(args.trials):
      s = ctrl.run_trial(goals[i], seed=args.seed * SEED_STRIDE + i, trial=i)
      results.append(s)
      print(s.line(), flush=True)
      if summary is not None:
        summary.write(json.dumps(dataclasses.asdict(s)) + "\n")
        summary.flush()
      if log is not None:
        log.flush()
      if s.outcome == "no_reset":
        print("error: the robot does not answer RESET", file=sys.stderr)
        code = 4
        break
      if s.outcome == "stopped" and not args.reset_after_stop:
        print(f"stopped ({s.stop_reason}); rerun or pass --reset-after-stop", file=sys.stderr)
        code = 3
        break
    ok = sum(r.success for r in results)
    print(
      f"success {ok}/{len(results)}; commands sent {ctrl.counts['commands_sent']}, "
      f"feedback accepted {ep.receiver.counts['accepted']}, dropped {ep.receiver.dropped}, "
      f"overruns {ctrl.counts['overruns']}"
      + (f"; learnt lead {ctrl.grip_lead_s:.3f} s" if cfg.grip_lead_gain > 0 else "")
      + (
        "; learnt friction "
        + ", ".join(
          f"{'+y' if d > 0 else '-y'} {mu:.3f}"
          + (f" (ratio {r:.2f})" if cfg.slide_ratio_max > 1 else "")
          for d, (mu, r) in ctrl.slide_priors.items()
          if mu is not None
        )
        if cfg.slide_learn
        and cfg.grip_model == "tilt"
        and any(mu is not None for mu, _ in ctrl.slide_priors.values())
        else ""
      ),
      flush=True,
    )
  return code


if __name__ == "__main__":
  sys.exit(main())
