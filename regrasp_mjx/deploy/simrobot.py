"""The simulated robot: the MuJoCo C twin behind the UDP protocol, with a synthetic camera.

``python -m regrasp_mjx.deploy.simrobot --port PORT [--camera-port CPORT] [--object cuboid]
[--camera-fps 30] [--camera-latency-ms 30] [--exposure-ms 0] [--readout-ms 0] [--loss 0] [--duplicate 0]
[--reorder 0] [--seed 0] [--realtime-factor 1] [--write-setup DIR] [--trial-log truth.csv]`` binds 127.0.0.1 (ports 0
pick free ones; the line ``simrobot: link HOST:PORT camera HOST:CPORT`` on stdout names them)
and serves until SIGINT/SIGTERM or ``--duration-s``.

What it does, on the clock ``run.ScaledClock(--realtime-factor)``:

- **Physics** runs in the twin's ``sim_dt`` substeps (4 ms by default) and is advanced to
  whatever time something needs the state (a control tick, a camera exposure), so it tracks the
  clock exactly.
- **Control ticks** every ``ctrl_dt`` (20 ms): the newest accepted COMMAND (or GLOVE) that had
  arrived by the tick's time (its send stamp in this clock; a tick that runs late, behind a
  frame's rendering, does not take a command sent after it) sets the wrist servo target and
  the grip; a FEEDBACK (wrist angle, velocity, grip closure, faults)
  stamped with the tick's time goes to the controller. STOP brakes the wrist where it is for as
  long as the commands carry it. With no valid COMMAND for ``command_timeout_s`` after the
  first of a trial, the robot holds the wrist and reports ``COMM_TIMEOUT``.
- **Grip**: the twin grips by itself within 10 mm of its goal; a robot grips when told. So the
  robot steps the twin's model directly (``RegraspSim`` for the model, randomization and
  reset; ``mdp.finger_target`` for the finger ramp, driven by the COMMAND's grip >= 0.5) and
  never calls ``RegraspSim.step``.
- **RESET** (goal, object position, seed) starts a trial: the seed reseeds the twin (friction
  and mass are drawn from ``--friction``/``--mass-g`` ranges), the object is put at
  ``object_mm`` (NaN: the palm centre), and an ACK answers. Goals beyond ``max_goal_mm`` and
  objects beyond ``max_object_mm`` are REFUSED.
- **Camera**: exposures at ``camera_fps`` (each ending at the last physics substep before its
  time, so it shows the object where it was at its stamp), each rendered (``synthetic.HandScene`` with the
  object at its simulated position; the camera is fixed to the hand; with ``--exposure-ms``,
  averaged over the object's positions while the shutter is open; with ``--readout-ms``, a
  rolling shutter, each row at its own time; stamped at the middle row's exposure middle) and
  JPEG-encoded at once, then sent ``camera_latency`` after the last row's exposure to every
  subscribed client (the stream format
  is in ``run.py``). Pixel noise comes from a bank of pre-drawn noise images at random offsets
  (drawing 300k Gaussians per frame would cost more than the rendering).
- **Impairments**: ``--loss`` etc. impair everything the robot sends on the link (FEEDBACK,
  ACK) through ``link.LossySocket``; ``--frame-loss`` drops camera datagrams.
- **Truth**: each trial's true outcome (object position at the grip command and at the end,
  overshoot, success = gripped, never off the palm and within the grip radius at the end) goes
  to ``--trial-log``.

Test hooks (attributes a test may flip while ``serve`` runs on a thread): ``feedback_enabled``
(False: the robot goes silent), ``marker_visible`` (False: frames without the marker).
Imports numpy, OpenCV, mujoco and the standard library only.
"""

from __future__ import annotations

import collections
import contextlib
import csv
import dataclasses
import math
import pathlib
import select
import signal
import socket
import sys
import threading
from collections.abc import Callable, Sequence

import cv2
import mujoco
import numpy as np

from regrasp_mjx import cmdline, config, io, mdp
from regrasp_mjx.config import EnvConfig
from regrasp_mjx.deploy import link, protocol, run
from regrasp_mjx.deploy import synthetic as S
from regrasp_mjx.deploy.calibrate import CameraCalibration
from regrasp_mjx.deploy.marker import ARUCO_IDS
from regrasp_mjx.sim import RegraspSim


@dataclasses.dataclass(frozen=True, kw_only=True)
class SimRobotConfig:
  """The simulated robot and its camera. Times are clock (simulated) seconds."""

  object: str = "cuboid"
  """Object asset."""
  friction_range: tuple[float, float] | None = None
  """Object-palm friction drawn per trial; None: nominal."""
  mass_range_g: tuple[float, float] | None = None
  """Object mass drawn per trial; None: nominal."""
  grip_latency_s: float = 0.0
  """Delay between the grip command and the fingers starting to close."""
  static_friction_ratio: float = 1.0
  """The object's static friction over its sliding friction (the trial's, drawn or nominal):
  at least 1. Above 1 the object sticks until the palm's tilt beats the static friction, then
  slides against the sliding one (``mdp.STICK_MM_S``, ``mdp.SLIP_MM_S``). MuJoCo's Coulomb contact has
  one coefficient, so the twin switches its geoms' friction between the two. 1: the twin's one
  coefficient, as in training."""
  wrist_offset_rad: float = 0.0
  """The wrist encoder's zero, off level by this (rad): FEEDBACK reports the palm's angle minus
  it, and a COMMAND's target is taken in the encoder's angle (the palm goes to target + this).
  0: level at zero, as in training."""
  camera_fps: float = 30.0
  camera_latency_s: float = 0.03
  """Exposure to the frame leaving the robot (rendering happens inside it when it fits)."""
  jpeg_quality: int = 85
  noise_sigma: float = 2.5
  """Pixel noise of the synthetic camera (grey levels)."""
  blur_sigma_px: float = 0.9
  exposure_s: float = 0.0
  """Shutter open time: a frame averages the scene over the ``exposure_s`` before its capture,
  so a sliding object smears (motion blur). 0: an instantaneous exposure."""
  readout_s: float = 0.0
  """Rolling shutter: the rows are exposed one after another, the top row first and the bottom
  row ``readout_s`` later (each for ``exposure_s``), so a sliding object is seen at its row's
  time. 0: a global shutter, every row at once."""
  command_timeout_s: float = 0.5
  """No valid COMMAND for this long after the first of a trial: hold and report COMM_TIMEOUT."""
  command_max_age_s: float = 0.1
  """COMMANDs older than this on arrival are dropped as stale."""
  max_goal_mm: float = 80.0
  """RESETs with a goal farther from the palm centre are refused."""
  max_object_mm: float = 60.0
  """RESETs placing the object farther than this are refused."""
  clock_offset_s: float | None = 0.0
  """Robot clock minus controller clock (receiver minus sender) for the age of COMMANDs: 0 on
  one host; None: estimate it."""

  def __post_init__(self):
    # A NaN noise_sigma would turn the noise off without a word (noise is added when sigma > 0).
    cmdline.check_fields(
      self,
      positive=("camera_fps", "command_timeout_s", "command_max_age_s", "max_goal_mm"),
      non_negative=(
        "camera_latency_s",
        "noise_sigma",
        "blur_sigma_px",
        "exposure_s",
        "readout_s",
        "max_object_mm",
      ),
    )
    for name in ("exposure_s", "readout_s"):  # a row's opening, and the rows' readout
      if getattr(self, name) >= 1.0 / self.camera_fps:
        raise ValueError(
          f"{name} {getattr(self, name)} must be shorter than the frame period "
          f"{1.0 / self.camera_fps:.4f} s (camera_fps {self.camera_fps})"
        )
    if not 1 <= self.jpeg_quality <= 100:
      raise ValueError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")
    if not (math.isfinite(self.wrist_offset_rad) and abs(self.wrist_offset_rad) <= 0.2):
      raise ValueError(
        f"wrist_offset_rad must be a finite number in [-0.2, 0.2], got {self.wrist_offset_rad}"
      )
    r = self.static_friction_ratio
    if not (math.isfinite(r) and 1.0 <= r <= 3.0):
      raise ValueError(f"static_friction_ratio must be a finite number in [1, 3], got {r}")
    if self.clock_offset_s is not None and not math.isfinite(self.clock_offset_s):
      raise ValueError(f"clock_offset_s must be finite or None, got {self.clock_offset_s}")
    self.env_config()  # the twin's part (object, ranges, latency), refused here, not later

  def env_config(self) -> EnvConfig:
    """The twin's EnvConfig (its __post_init__ checks the object, ranges and latency)."""
    return EnvConfig(
      object=self.object,
      friction_range=self.friction_range,
      mass_range_g=self.mass_range_g,
      grip_latency_s=self.grip_latency_s,
      static_friction_ratio_range=EnvConfig.fixed_static_ratio(self.static_friction_ratio),
    )


EXPOSURE_STEP_MM = 0.5
"""Travel between the instants an exposure is rendered at (0.7 px on the default camera,
under its 0.9 px optical blur)."""
EXPOSURE_MAX_SAMPLES = 16
ROLLING_MAX_SAMPLES = 48
"""A rolling shutter's instants span its readout too, each one seen by a band of rows."""


def _instants(travel_mm: float, cap: int) -> int:
  """One instant per ``EXPOSURE_STEP_MM`` of travel plus one, at most ``cap``."""
  return int(min(cap, max(1, math.ceil(travel_mm / EXPOSURE_STEP_MM) + 1)))


def exposure_times(t_end: float, exposure_s: float, travel_mm: float) -> np.ndarray:
  """The instants an exposure of ``exposure_s`` ending at ``t_end`` is rendered at: evenly
  spaced (each the middle of its share of the shutter time), one per ``EXPOSURE_STEP_MM`` of
  ``travel_mm`` plus one, at most ``EXPOSURE_MAX_SAMPLES``; one, ``t_end``, for no travel."""
  k = _instants(travel_mm, EXPOSURE_MAX_SAMPLES)
  if k == 1:
    return np.array([t_end])
  return t_end - exposure_s + (np.arange(k) + 0.5) * (exposure_s / k)


def shutter_times(
  t_end: float, exposure_s: float, readout_s: float, travel_mm: float
) -> np.ndarray:
  """The instants a frame whose last row closes at ``t_end`` is rendered at. A global shutter
  (``readout_s`` 0): ``exposure_times``. A rolling one: evenly spaced from the first row's
  opening, ``t_end - readout_s - exposure_s``, to ``t_end``, both included, one per
  ``EXPOSURE_STEP_MM`` of ``travel_mm`` (the object's travel in that span) plus one, at most
  ``ROLLING_MAX_SAMPLES``; the rows weigh them (``row_openings``, ``synthetic.shutter_weights``)."""
  if readout_s <= 0:
    return exposure_times(t_end, exposure_s, travel_mm)
  k = _instants(travel_mm, ROLLING_MAX_SAMPLES)
  if k == 1:
    return np.array([t_end])
  return np.linspace(t_end - readout_s - exposure_s, t_end, k)


def row_openings(t_end: float, exposure_s: float, readout_s: float, rows: int) -> np.ndarray:
  """When each of ``rows`` image rows opens, top row first, for a frame whose last row closes
  at ``t_end``: row ``i`` is open from ``t_end - readout_s - exposure_s + readout_s * i / (rows -
  1)`` for ``exposure_s``."""
  return t_end - readout_s - exposure_s + readout_s * np.arange(rows) / max(rows - 1, 1)


def shutter(
  t_end: float, exposure_s: float, readout_s: float, travel_mm: float, rows: int
) -> tuple[np.ndarray, np.ndarray | None]:
  """A frame's instants (``shutter_times``) and, for a rolling shutter that sees more than one,
  the ``rows`` image rows' weights of them (``[rows, N]``, ``synthetic.shutter_weights`` over
  ``row_openings``); None: every row sees their mean."""
  times = shutter_times(t_end, exposure_s, readout_s, travel_mm)
  if readout_s <= 0 or len(times) == 1:
    return times, None
  return times, S.shutter_weights(
    times, row_openings(t_end, exposure_s, readout_s, rows), exposure_s
  )


def capture_time(t_end: float, exposure_s: float, readout_s: float) -> float:
  """A frame's stamp: the middle of its middle row's opening (the last row closing at
  ``t_end``), the instant a smeared marker's centre shows on that row."""
  return t_end - readout_s / 2 - exposure_s / 2


class Renderer:
  """The hand camera: noiseless ``synthetic`` frames plus noise from a pre-drawn bank."""

  _PAD = 64

  def __init__(
    self,
    scene: S.HandScene,
    camera: CameraCalibration,
    *,
    noise_sigma: float = 2.5,
    blur_sigma_px: float = 0.9,
    seed: int = 0,
    bank: int = 4,
  ):
    self.scene, self.camera = scene, camera
    self.imaging = S.Imaging(noise_sigma=0.0, blur_sigma_px=blur_sigma_px, supersample=1)
    self._rng = np.random.default_rng(seed)
    w, h = camera.image_size
    self._size = (w, h)
    if noise_sigma > 0:
      n = np.rint(self._rng.normal(0.0, noise_sigma, (bank, h + self._PAD, w + self._PAD)))
      # Saturating uint8 add and subtract of the two halves add signed noise without a cast.
      self._pos = np.clip(n, 0, 255).astype(np.uint8)
      self._neg = np.clip(-n, 0, 255).astype(np.uint8)
    else:
      self._pos = self._neg = None
    self.render(0.0)  # the first frame builds the distortion map (~0.1 s): not mid-trial

  def render(
    self,
    object_mm: float | Sequence[float],
    marker: bool = True,
    row_weights: np.ndarray | None = None,
  ) -> np.ndarray:
    """A frame with the object at ``object_mm``, or exposed over the positions of a sequence
    (motion blur; with ``row_weights`` ``[H, N]``, a rolling shutter's rows weigh them); past the
    palm's end it has fallen off (and would reach behind the camera), so only the palm is drawn
    at that instant."""
    ys = [object_mm] if np.isscalar(object_mm) else list(object_mm)
    sets = []
    for y in ys:
      plates, _ = self.scene.plates(y if math.isfinite(y) else 0.0)
      if not (math.isfinite(y) and abs(y) <= self.scene.palm_mm[1] / 2):
        plates = plates[:1]  # the palm is listed first
      elif not marker:
        plates = plates[:-1]  # and the object marker last
      sets.append(plates)
    img = S.render_exposure(self.camera, sets, self.imaging, row_weights=row_weights)
    if self._pos is not None:
      w, h = self._size
      k = int(self._rng.integers(len(self._pos)))
      x, y = (int(v) for v in self._rng.integers(self._PAD, size=2))
      cv2.add(img, self._pos[k, y : y + h, x : x + w], dst=img)
      cv2.subtract(img, self._neg[k, y : y + h, x : x + w], dst=img)
    return img


@dataclasses.dataclass
class TrialTruth:
  """The true outcome of one trial (what the controller's estimates are judged against)."""

  trial: int
  seed: int
  goal_mm: float
  friction: float
  """The sliding friction (and the static one with ``static_friction_ratio`` 1)."""
  mass_g: float
  static_friction: float = math.nan
  gripped: bool = False
  t_grip_s: float = math.nan
  object_at_grip_mm: float = math.nan
  final_mm: float = math.nan
  final_error_mm: float = math.nan
  overshoot_mm: float = 0.0
  left_palm: bool = False
  """The object slid off the palm at some tick (|O_p| > ``EnvConfig.support_mm``): it fell, and
  the trial failed even where it swung back to the goal below the palm."""
  success: bool = False
  duration_s: float = 0.0


TRUTH_COLUMNS = tuple(f.name for f in dataclasses.fields(TrialTruth))


class SimRobot:
  """The twin, a protocol endpoint, a camera server; ``serve`` runs them on the clock."""

  def __init__(
    self,
    cfg: SimRobotConfig = SimRobotConfig(),
    *,
    bind: link.Address = (link.LOOPBACK, 0),
    camera_bind: link.Address | None = (link.LOOPBACK, 0),
    clock: run.ScaledClock | None = None,
    seed: int = 0,
    impairments: link.Impairments | None = None,
    frame_loss: float = 0.0,
    scene: S.HandScene | None = None,
    camera: CameraCalibration | None = None,
    on_trial: Callable[[TrialTruth], None] | None = None,
  ):
    self.cfg = cfg
    self.clock = clock or run.ScaledClock(1.0)
    self.env_cfg = cfg.env_config()
    self.sim = RegraspSim(self.env_cfg, seed)
    self.scene = scene or S.HandScene()
    self.camera = camera or S.realsense_like_camera()
    self.renderer = Renderer(
      self.scene,
      self.camera,
      noise_sigma=cfg.noise_sigma,
      blur_sigma_px=cfg.blur_sigma_px,
      seed=seed + 1,
    )
    clk = self.clock
    wrap = None if impairments is None else (lambda s: link.LossySocket(s, impairments, seed, clk))
    receiver = protocol.Receiver(
      cfg.command_max_age_s,
      types=[protocol.MsgType.COMMAND, protocol.MsgType.RESET, protocol.MsgType.GLOVE],
      clock_offset_s=cfg.clock_offset_s,
      clock=clk,
    )
    self.link = link.UdpEndpoint(bind, receiver=receiver, wrap=wrap, clock=clk)
    self._cam: socket.socket | None = None
    if camera_bind is not None:
      self._cam = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
      try:
        self._cam.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        self._cam.bind(camera_bind)
        self._cam.setblocking(False)
      except OSError:  # the link is bound already: a failed constructor must not leak it
        self._cam.close()
        self.link.close()
        raise
    self._frame_rng = np.random.default_rng(seed + 2)
    self.frame_loss = frame_loss
    self.on_trial = on_trial
    self.feedback_enabled = True
    self.marker_visible = True
    self.counts: dict[str, int] = dict.fromkeys(
      (
        "ticks",
        "feedback_sent",
        "frames_rendered",
        "frames_sent",
        "frames_lost",
        "frames_skipped",
        "tick_overruns",
        "resets",
        "refused",
        "comm_timeouts",
        "render_errors",
      ),
      0,
    )
    self.trials: list[TrialTruth] = []
    self._subscribers: dict[link.Address, float] = {}
    self._pending_frames: collections.deque = collections.deque()
    self._stop = threading.Event()
    now = self.clock()
    # The object's recent positions (clock time, mm), for exposures that last (motion blur)
    # and rows exposed one after another (a rolling shutter).
    self._shutter_s = cfg.exposure_s + cfg.readout_s
    self._history: collections.deque = collections.deque(
      maxlen=int(self._shutter_s / self.env_cfg.sim_dt) + 3
    )
    self._t_phys = now
    self._history.append((now, self.sim.object_mm))
    self._next_tick = now + self.env_cfg.ctrl_dt
    self._next_frame = now
    self._frame_seq = 0
    self._trial: TrialTruth | None = None
    self._last_reset: protocol.Reset | None = None
    self._trial_t0 = now
    self._start_mm = 0.0
    self._reset_state()

  # -- addresses -------------------------------------------------------------------------------

  @property
  def address(self) -> link.Address:
    return self.link.address

  @property
  def camera_address(self) -> link.Address | None:
    return None if self._cam is None else self._cam.getsockname()

  # -- state -----------------------------------------------------------------------------------

  def _reset_state(self) -> None:
    self._target = self.sim.wrist_rad
    self._grip = False
    self._grip_steps = 0
    self._braking: float | None = None  # the angle a STOP holds, while STOP is commanded
    self._command: protocol.Command | protocol.Glove | None = None
    self._t_command = -math.inf
    self._armed = False  # a COMMAND has taken effect since the last RESET
    # COMMANDs (and GLOVEs) read but not yet in effect: (arrival time, body), oldest first.
    self._inbox: collections.deque = collections.deque()
    self._timed_out = False

  def _advance_to(self, t: float) -> None:
    """Steps the physics in ``sim_dt`` substeps up to clock time ``t`` (never backwards)."""
    dt = self.env_cfg.sim_dt
    n = int((t - self._t_phys) / dt + 1e-9)
    if n <= 0:
      return
    if self._shutter_s <= 0 and self.env_cfg.static_friction_ratio_range is None:
      mujoco.mj_step(self.sim.m, self.sim.d, nstep=n)
      self._t_phys += n * dt
      return
    for _ in range(n):  # one substep at a time: the friction's state, the object's history
      self.sim.substep()
      self._t_phys += dt
      if self._shutter_s > 0:
        self._history.append((self._t_phys, self.sim.object_mm))

  def _exposed_positions(self, t: float) -> tuple[list[float], np.ndarray | None]:
    """The object's positions (mm) at the ``shutter_times`` of the frame whose last row closes
    at ``t``, from the physics' history (before the trial's reset, where it was placed), and for
    a rolling shutter the rows' weights of them (``[H, N]``; None: every row sees their mean)."""
    e, r = self.cfg.exposure_s, self.cfg.readout_s
    if e + r <= 0:
      return [self.sim.object_mm], None
    ts, ys = (np.array(v) for v in zip(*self._history, strict=True))
    if not np.isfinite(ys).all():
      return [math.nan], None
    t0 = t - e - r
    inside = (ts > t0) & (ts < t)
    travel = np.ptp(np.concatenate([np.interp([t0, t], ts, ys), ys[inside]]))
    times, weights = shutter(t, e, r, travel, self.renderer.camera.image_size[1])
    return [float(y) for y in np.interp(times, ts, ys)], weights

  # -- messages --------------------------------------------------------------------------------

  def _receive(self, now: float) -> None:
    for msg in self.link.recv(0.0):
      body = msg.body
      if isinstance(body, protocol.Reset):
        self._on_reset(msg, now)
      elif isinstance(body, protocol.Command | protocol.Glove):
        # In effect from when it arrived (its send stamp in this clock; on one host the
        # transit is microseconds), not from when this loop read it: a loop held up by a
        # frame's rendering runs the ticks that fell due meanwhile late, and a command read then
        # must not reach the physics at a tick before it was even sent.
        offset = self.link.receiver.offset_s
        t_arrival = now if offset is None else min(now, msg.t_send + offset)
        if self._inbox:
          t_arrival = max(t_arrival, self._inbox[-1][0])
        self._inbox.append((t_arrival, body))
    if self._cam is not None:
      for _ in range(64):
        try:
          data, src = self._cam.recvfrom(64)
        except (BlockingIOError, InterruptedError):
          break
        except OSError:
          continue
        if data == run.SUBSCRIBE:
          self._subscribers[src] = now

  def _on_reset(self, msg: protocol.Message, now: float) -> None:
    body, cfg = msg.body, self.cfg
    obj = body.object_mm
    far = not math.isnan(obj) and abs(obj) > cfg.max_object_mm
    if abs(body.goal_mm) > cfg.max_goal_mm or far:
      self.counts["refused"] += 1
      self.link.send(protocol.Ack(protocol.MsgType.RESET, msg.seq, protocol.AckStatus.REFUSED))
      return
    last = self._last_reset
    idle = not (self._armed or self._inbox)
    if self._trial is not None and idle and last is not None and body.same_as(last):
      # A resend whose ACK was lost: no COMMAND has run since, so the trial is as it began.
      self.link.send(protocol.Ack(protocol.MsgType.RESET, msg.seq))
      return
    self._last_reset = body
    self._finish_trial(now)
    sim = self.sim
    sim.rng = np.random.default_rng(body.seed)
    sim.reset(goal_mm=body.goal_mm)
    if not math.isnan(obj):
      sim.d.qpos[sim.ids.object_y_qpos] = obj / 1000.0
      mujoco.mj_forward(sim.m, sim.d)
    self._reset_state()
    self._t_phys = now
    self._history.clear()
    self._history.append((now, sim.object_mm))
    self._next_tick = now + self.env_cfg.ctrl_dt
    self._trial = TrialTruth(
      trial=self.counts["resets"],
      seed=body.seed,
      goal_mm=body.goal_mm,
      friction=sim.friction,
      mass_g=sim.mass_g,
      static_friction=sim.friction * cfg.static_friction_ratio,
    )
    self._trial_t0 = now
    self._start_mm = sim.object_mm
    self.counts["resets"] += 1
    self.link.send(protocol.Ack(protocol.MsgType.RESET, msg.seq))

  def _finish_trial(self, now: float) -> None:
    tr = self._trial
    if tr is None:
      return
    self._advance_to(now)
    tr.final_mm = self.sim.object_mm if self.sim.finite else math.nan
    tr.final_error_mm = abs(tr.final_mm - tr.goal_mm)
    ok = tr.gripped and not tr.left_palm
    tr.success = ok and tr.final_error_mm <= self.env_cfg.grip_radius_mm
    tr.duration_s = now - self._trial_t0
    self.trials.append(tr)
    self._trial = None
    if self.on_trial is not None:
      self.on_trial(tr)

  # -- control tick ----------------------------------------------------------------------------

  def _tick(self, t: float) -> None:
    while self._inbox and self._inbox[0][0] <= t:  # the newest command that arrived by t
      self._t_command, self._command = self._inbox.popleft()
      self._armed = True
    self._advance_to(t)
    sim, cfg, ecfg = self.sim, self.cfg, self.env_cfg
    self.counts["ticks"] += 1
    finite = self.sim.finite
    angle = sim.wrist_rad if finite else 0.0
    timed_out = self._armed and t - self._t_command > cfg.command_timeout_s
    if timed_out and not self._timed_out:
      self.counts["comm_timeouts"] += 1
      self._target = angle  # hold where it is
    self._timed_out = timed_out
    cmd = self._command
    if cmd is not None and not timed_out:
      stop = isinstance(cmd, protocol.Command) and cmd.stop
      if stop:
        if self._braking is None:
          self._braking = angle
        self._target = self._braking
      else:
        self._braking = None
        target = cmd.wrist_target_rad + cfg.wrist_offset_rad  # the encoder's angle to the palm's
        self._target = float(np.clip(target, -0.88, 0.88))
      self._grip = cmd.grip >= 0.5
    finger = float(mdp.finger_target(self._grip, self._grip_steps, ecfg))
    self._grip_steps = self._grip_steps + 1 if self._grip else 0
    sim.d.ctrl[sim.ids.wrist_act] = self._target
    sim.d.ctrl[sim.ids.finger_act] = finger
    tr = self._trial
    if tr is not None and finite:
      obj = sim.object_mm
      direction = 1.0 if tr.goal_mm >= self._start_mm else -1.0
      tr.overshoot_mm = max(tr.overshoot_mm, direction * (obj - tr.goal_mm))
      tr.left_palm |= abs(obj) > ecfg.support_mm
      if self._grip and not tr.gripped:
        tr.gripped, tr.t_grip_s, tr.object_at_grip_mm = True, t - self._trial_t0, obj
    if not self.feedback_enabled or self.link.peer is None:
      return
    faults = protocol.Fault(0)
    vel = float(sim.d.qvel[sim.ids.wrist_dof]) if finite else 0.0
    if not finite or abs(vel) > protocol.WRIST_VELOCITY_LIMIT_RAD_S:
      faults |= protocol.Fault.SENSOR
      vel = float(np.clip(vel, -protocol.WRIST_VELOCITY_LIMIT_RAD_S, 50.0))
    if timed_out:
      faults |= protocol.Fault.COMM_TIMEOUT
    grip_state = float(np.clip(finger / mdp.FINGER_CLOSED, 0.0, 1.0))
    measured = angle - cfg.wrist_offset_rad if finite else 0.0  # the encoder's
    data = self.link.sender.pack(protocol.Feedback(measured, vel, grip_state, faults), t_send=t)
    self.counts["feedback_sent"] += self.link.send_bytes(data)

  # -- camera ----------------------------------------------------------------------------------

  def _expose(self, t: float, now: float) -> None:
    fresh = {a: ts for a, ts in self._subscribers.items() if now - ts <= run.SUBSCRIPTION_S}
    self._subscribers = fresh
    if not fresh or self._cam is None:
      return
    self._advance_to(t)
    # The physics moves in whole substeps, so the frame ends at the last one before t (up to
    # sim_dt early): stamped, and sent, from there, it shows the object exactly where it was
    # at its stamp (stamped at t, a frame without an exposure showed it 2 ms stale on average).
    t = self._t_phys
    ys, weights = self._exposed_positions(t) if self.sim.finite else ([math.nan], None)
    try:
      img = self.renderer.render(ys, marker=self.marker_visible, row_weights=weights)
    except (ValueError, cv2.error):  # a frame lost, as a camera loses one; the loop goes on
      self.counts["render_errors"] += 1
      return
    t_capture = capture_time(t, self.cfg.exposure_s, self.cfg.readout_s)
    body = run.encode_frame(img, self._frame_seq, t_capture, self.cfg.jpeg_quality)
    self._frame_seq += 1
    self.counts["frames_rendered"] += 1
    self._pending_frames.append((t + self.cfg.camera_latency_s, body))

  def _deliver_frames(self, now: float) -> None:
    while self._pending_frames and self._pending_frames[0][0] <= now:
      _, body = self._pending_frames.popleft()
      data = run.stamp_frame(body, now)
      for addr in self._subscribers:
        if self.frame_loss and self._frame_rng.random() < self.frame_loss:
          self.counts["frames_lost"] += 1
          continue
        try:
          self._cam.sendto(data, addr)
          self.counts["frames_sent"] += 1
        except OSError:
          self.counts["frames_lost"] += 1

  # -- the loop --------------------------------------------------------------------------------

  def stop(self) -> None:
    """Makes ``serve`` return (from another thread or a signal handler)."""
    self._stop.set()

  def serve(self, duration_s: float | None = None) -> None:
    """Runs until ``stop()`` or ``duration_s`` clock seconds; then records the open trial."""
    clock, dt = self.clock, self.env_cfg.ctrl_dt
    period = 1.0 / self.cfg.camera_fps
    now = clock()
    t_end = math.inf if duration_s is None else now + duration_s
    self._next_tick = max(self._next_tick, now)
    self._next_frame = max(self._next_frame, now)
    fds = [self.link.socket] + ([self._cam] if self._cam is not None else [])
    pump = getattr(self.link.socket, "pump", None)
    while not self._stop.is_set() and now < t_end:
      self._receive(now)
      # Ticks and exposures in time order, so each sees the physics at its own time.
      while min(self._next_tick, self._next_frame) <= now:
        if self._next_tick <= self._next_frame:
          self._tick(self._next_tick)
          self._next_tick += dt
          if now - self._next_tick > 5 * dt:  # far behind (CPU starved): skip, do not burst
            self.counts["tick_overruns"] += 1
            self._next_tick = now
        else:
          self._expose(self._next_frame, now)
          self._next_frame += period
          if now - self._next_frame > period:
            self.counts["frames_skipped"] += 1
            self._next_frame = now + period
          self._receive(clock())  # what arrived while the frame rendered, before the next tick
      self._deliver_frames(clock())
      if pump is not None:
        pump()
      due = min(self._next_tick, self._next_frame, t_end)
      if self._pending_frames:
        due = min(due, self._pending_frames[0][0])
      rest = due - clock()
      if rest > 0:
        select.select(fds, [], [], clock.wall(rest))
      now = clock()
    self._finish_trial(clock())

  def close(self) -> None:
    self.link.close()
    if self._cam is not None:
      self._cam.close()

  def __enter__(self) -> SimRobot:
    return self

  def __exit__(self, *exc) -> None:
    self.close()


def write_setup(
  directory: str | pathlib.Path, robot: SimRobot
) -> tuple[pathlib.Path, pathlib.Path]:
  """Writes ``camera.json`` (intrinsics) and ``marker.json`` (``run.MarkerSetup``) for it."""
  d = pathlib.Path(directory)
  d.mkdir(parents=True, exist_ok=True)
  cam = robot.camera.save(d / "camera.json")
  marker = run.MarkerSetup.from_scene(robot.scene).save(d / "marker.json")
  return cam, marker


def _range(text: str | None, flag: str = "range") -> tuple[float, float] | None:
  if text is None:
    return None
  try:
    parts = [float(v) for v in text.split(",")]
  except ValueError:
    parts = []
  if len(parts) == 1:
    parts *= 2
  if len(parts) != 2:
    raise ValueError(f"{flag} expects LO,HI or one number, got {text!r}")
  return parts[0], parts[1]


def _check_flags(args) -> None:
  """Raises ValueError naming the first flag whose value the robot cannot run with."""
  for flag, port in (("--port", args.port), ("--camera-port", args.camera_port)):
    if not 0 <= port < 65536:
      raise ValueError(f"{flag} must be in [0, 65535], got {port}")
  if not 0 <= args.frame_loss <= 1:
    raise ValueError(f"--frame-loss must be a probability in [0, 1], got {args.frame_loss}")
  if not 0 <= args.seed < 2**63:  # numpy's generators take non-negative seeds (seed + 2 is used)
    raise ValueError(f"--seed must be an integer in [0, 2**63), got {args.seed}")
  for flag, v, low in (
    ("--camera-fps", args.camera_fps, ">"),
    ("--command-timeout-s", args.command_timeout_s, ">"),
    ("--camera-latency-ms", args.camera_latency_ms, ">="),
    ("--noise-sigma", args.noise_sigma, ">="),
    ("--exposure-ms", args.exposure_ms, ">="),
    ("--readout-ms", args.readout_ms, ">="),
  ):
    if not (math.isfinite(v) and (v > 0 if low == ">" else v >= 0)):
      raise ValueError(f"{flag} must be a finite number {low} 0, got {v}")
  for flag, v in (("--exposure-ms", args.exposure_ms), ("--readout-ms", args.readout_ms)):
    if v >= 1000.0 / args.camera_fps:
      raise ValueError(
        f"{flag} must be shorter than the frame period {1000.0 / args.camera_fps:.1f} ms "
        f"(--camera-fps {args.camera_fps}), got {v}"
      )
  if not 1 <= args.jpeg_quality <= 100:
    raise ValueError(f"--jpeg-quality must be in [1, 100], got {args.jpeg_quality}")
  ref, ids = args.reference_marker, S.HandScene.marker_id
  if ref is not None and not (0 <= ref < ARUCO_IDS and ref != ids):
    raise ValueError(
      f"--reference-marker must be an ArUco id in [0, {ARUCO_IDS - 1}] other than the "
      f"object's {ids}, got {ref}"
    )
  r = args.static_friction_ratio
  if not (math.isfinite(r) and 1.0 <= r <= 3.0):
    raise ValueError(f"--static-friction-ratio must be in [1, 3] (static over sliding), got {r}")
  if not (math.isfinite(args.wrist_offset_rad) and abs(args.wrist_offset_rad) <= 0.2):
    raise ValueError(f"--wrist-offset-rad must be in [-0.2, 0.2], got {args.wrist_offset_rad}")
  if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s >= 0):
    raise ValueError(
      f"--duration-s must be a finite number >= 0 (leave it out to serve until SIGINT), "
      f"got {args.duration_s}"
    )
  friction = _range(args.friction, "--friction")
  ratio = args.static_friction_ratio
  both = (
    f"{args.friction} --static-friction-ratio {ratio:g}" if args.friction and ratio != 1 else None
  )
  config.check_env_flags(  # the twin's EnvConfig checks, each flag's alone, then the pair
    args.object,
    (
      ("--friction", args.friction, {"friction_range": friction}),
      ("--mass-g", args.mass_g, {"mass_range_g": _range(args.mass_g, "--mass-g")}),
      ("--grip-latency-s", args.grip_latency_s, {"grip_latency_s": args.grip_latency_s}),
      (
        "--friction",
        both,
        {"friction_range": friction, "static_friction_ratio_range": (ratio, ratio)},
      ),
    ),
  )


def main(argv: Sequence[str] | None = None) -> int:
  from regrasp_mjx.cmdline import Parser  # usage errors as one line

  p = Parser(prog="python -m regrasp_mjx.deploy.simrobot", description=__doc__.split("\n")[0])
  p.add_argument("--host", default=link.LOOPBACK, help="bind address (default 127.0.0.1)")
  p.add_argument("--port", type=int, default=0, help="protocol port (0: any free one)")
  p.add_argument("--camera-port", type=int, default=0, help="frame stream port (0: any)")
  p.add_argument("--object", default="cuboid")
  p.add_argument("--friction", help="LO,HI per-trial friction range (default nominal)")
  p.add_argument("--mass-g", help="LO,HI per-trial mass range in g (default nominal)")
  p.add_argument("--grip-latency-s", type=float, default=0.0)
  p.add_argument(
    "--static-friction-ratio",
    type=float,
    default=1.0,
    help="static over sliding friction, 1-3 (default 1: MuJoCo's one coefficient)",
  )
  p.add_argument(
    "--wrist-offset-rad",
    type=float,
    default=0.0,
    help="the wrist encoder's zero off level (rad, |x| <= 0.2; default 0)",
  )
  p.add_argument("--camera-fps", type=float, default=30.0)
  p.add_argument("--camera-latency-ms", type=float, default=30.0)
  p.add_argument("--jpeg-quality", type=int, default=85)
  p.add_argument("--noise-sigma", type=float, default=2.5)
  p.add_argument(
    "--exposure-ms", type=float, default=0.0, help="shutter open time (motion blur; default 0)"
  )
  p.add_argument(
    "--readout-ms",
    type=float,
    default=0.0,
    help="rolling shutter: top row to bottom row (default 0, a global shutter)",
  )
  p.add_argument("--command-timeout-s", type=float, default=0.5)
  p.add_argument("--frame-loss", type=float, default=0.0, help="camera datagram loss probability")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--realtime-factor", type=float, default=1.0)
  p.add_argument("--duration-s", type=float, default=None, help="stop after this (clock) time")
  p.add_argument(
    "--reference-marker",
    type=int,
    help="ArUco id of a marker fixed on the palm beside the rail (default none); "
    "--write-setup's marker.json then locates the camera by it, not by its fixed pose",
  )
  p.add_argument("--write-setup", help="write camera.json and marker.json into this folder")
  p.add_argument("--trial-log", help="CSV of each trial's true outcome")
  run.add_impairment_args(p)
  args = p.parse_args(argv)
  cv2.setNumThreads(1)
  log_f = writer = None  # the trial log, opened once the robot is bound
  opened = contextlib.ExitStack()  # closed on a refusal, or after serving

  def on_trial(tr: TrialTruth) -> None:
    if writer is not None:
      writer.writerow(dataclasses.asdict(tr))
      log_f.flush()

  try:
    _check_flags(args)
    if args.trial_log:
      cmdline.check_output(args.trial_log, "--trial-log", "a CSV file")
    if args.write_setup:
      cmdline.check_output(args.write_setup, "--write-setup")
    cfg = SimRobotConfig(
      object=args.object,
      friction_range=_range(args.friction, "--friction"),
      mass_range_g=_range(args.mass_g, "--mass-g"),
      grip_latency_s=args.grip_latency_s,
      static_friction_ratio=args.static_friction_ratio,
      wrist_offset_rad=args.wrist_offset_rad,
      camera_fps=args.camera_fps,
      camera_latency_s=args.camera_latency_ms / 1000.0,
      jpeg_quality=args.jpeg_quality,
      noise_sigma=args.noise_sigma,
      exposure_s=args.exposure_ms / 1000.0,
      readout_s=args.readout_ms / 1000.0,
      command_timeout_s=args.command_timeout_s,
    )
    clock = run.ScaledClock(args.realtime_factor)
    imp = run._impairments(args)
    host = run.host_arg(args.host)
    try:
      robot = opened.enter_context(
        SimRobot(
          cfg,
          bind=(host, args.port),
          camera_bind=(host, args.camera_port),
          clock=clock,
          seed=args.seed,
          impairments=imp,
          frame_loss=args.frame_loss,
          scene=S.HandScene(reference_marker_id=args.reference_marker),
          on_trial=on_trial,
        )
      )
    except OSError as e:  # EADDRNOTAVAIL (not this host's address), EADDRINUSE (a taken port)
      raise ValueError(
        f"--host {args.host} --port {args.port} --camera-port {args.camera_port}: cannot bind "
        f"({run.os_reason(e)})"
      ) from None
    if args.trial_log:  # opened last: a run refused above leaves no empty log behind
      log_f = opened.enter_context(io.open_log(args.trial_log))
      writer = csv.DictWriter(log_f, TRUTH_COLUMNS)
      writer.writeheader()
  except (ValueError, OSError) as e:
    opened.close()
    print(f"error: {e}", file=sys.stderr)
    return 2
  with opened:
    if args.write_setup:
      write_setup(args.write_setup, robot)
    for sig in (signal.SIGINT, signal.SIGTERM):
      signal.signal(sig, lambda *_: robot.stop())
    host, port = robot.address
    chost, cport = robot.camera_address
    print(f"simrobot: link {host}:{port} camera {chost}:{cport}", flush=True)
    robot.serve(args.duration_s)
    ok = sum(t.success for t in robot.trials)
    print(
      f"simrobot: {len(robot.trials)} trials, {ok} successful; "
      + ", ".join(f"{k} {v}" for k, v in robot.counts.items())
      + f"; link {robot.link.counts}",
      flush=True,
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
