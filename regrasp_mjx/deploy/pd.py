"""Wrist PD controller, and the safety filter and watchdog between the policy and the link.

The policy moves its wrist target in 0.01 rad steps; on the robot the paper turns the target
into wrist motion with a PD controller with Kp = 0.1 (no Kd is given, so ``kd`` defaults to 0).
``SafetyFilter`` wraps the PD law with a ``Watchdog`` and is the only place a wrist command is
produced: whatever it is fed, its command is finite and within ±``limit_rad``. Pure logic: the
caller passes times (its own ``time.monotonic()``), and nothing here touches a socket.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from typing import NamedTuple

from regrasp_mjx.deploy import protocol


class PDOutput(NamedTuple):
  """One PD step."""

  command_rad: float
  """Wrist position command, rad, within ±limit_rad."""
  velocity_rad_s: float
  """The command's implied velocity (command - angle) / dt, rad/s; within ±max_rate_rad_s
  unless the measured angle lies outside ±limit_rad and the command pulls it back."""


class PDController:
  """Discrete PID on the wrist angle, producing a position command every ``dt`` seconds.

  With target ``r`` (first clipped to ±limit), measured angle ``y``, ``y'`` its rate and ``I``
  the integral term (rad, 0 at first)::

    e    = r - y
    I    = clip(I + ki * e * dt, -i_limit_rad, +i_limit_rad)
    step = kp * e + I - kd * y'                   # derivative on measurement; 0 on the first step
    step = clip(step, -max_rate_rad_s * dt, +max_rate_rad_s * dt)
    u    = clip(y + step, -limit_rad, +limit_rad)
    u    = clip(u, u_prev - max_rate_rad_s * dt, u_prev + max_rate_rad_s * dt)  # after the first
    v    = (u - y) / dt

  The last line limits the command's own rate: a measured angle that jumps (one glitched
  feedback sample, 0.6 rad where the wrist is at 0.1) cannot carry the command with it (it had
  sent 0.56 rad, a 23 rad/s jump); the command moves at most ``max_rate_rad_s`` whatever the
  feedback does. With a servo that sags ``delta`` under its load, the law holds the wrist only
  while ``delta <= max_rate_rad_s * dt`` (0.04 rad at the controller's defaults; the simulated
  robot's is 0.015-0.02 rad): a larger sag needs a larger rate limit.

  The rate ``y'``: given each angle's measurement time (``step(..., t_angle=)``, as
  ``SafetyFilter`` does), ``(y - y_prev) / (t - t_prev)`` between the two newest samples, and the
  same estimate again on a tick whose sample is not new (feedback slower than the ticks, or one
  lost); without times, ``(y - y_prev) / dt``, each call a new sample (with feedback at half the
  tick rate that read 0 on one tick and twice the rate on the next).

  The derivative acts on the measurement, not the error (``d e/dt = d r/dt - d y/dt`` with the
  target term dropped), because the policy's target moves in steps and an error derivative would
  kick the wrist on every one. ``kd`` has units of seconds.

  Why an integral: the wrist is a soft position servo under the hand's gravity load, so it sits a
  deflection ``delta`` away from its command. The P law settles where ``kp * e = delta``, an error
  of ``delta / kp`` (0.15-0.2 rad at kp = 0.1 in the simulated robot: the wrist never returns to
  its start). ``I`` takes over ``delta`` and the error goes to 0. ``ki`` is in 1/s; 0 (the
  default, the paper's PD) switches it off. Anti-windup: ``I`` is clamped to ±``i_limit_rad`` and
  is not integrated further while the step is saturated at the rate limit or the command at the
  position limit in the direction ``e`` pushes (conditional integration), so a long ramp or a
  blocked wrist cannot wind it up. ``reset()`` forgets ``y_prev`` and ``I``; ``pause()`` forgets
  ``y_prev`` (and the rate) only (``SafetyFilter`` calls it on HOLD, so resuming neither kicks nor loses the
  load the integral carries). Inputs must be finite and the angle plausible,
  |y| <= ``protocol.WRIST_MEASURED_LIMIT_RAD`` (ValueError otherwise); ``SafetyFilter``
  guarantees that.
  """

  def __init__(
    self,
    *,
    kp: float = 0.1,
    kd: float = 0.0,
    ki: float = 0.0,
    i_limit_rad: float = 0.1,
    dt: float,
    max_rate_rad_s: float,
    limit_rad: float = protocol.WRIST_LIMIT_RAD,
  ):
    for name, v in (("kp", kp), ("kd", kd), ("ki", ki), ("i_limit_rad", i_limit_rad)):
      if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"{name}={v} must be finite and >= 0")
    for name, v in (("dt", dt), ("max_rate_rad_s", max_rate_rad_s)):
      if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name}={v} must be finite and > 0")
    if not 0 < limit_rad <= protocol.WRIST_LIMIT_RAD:
      raise ValueError(f"limit_rad={limit_rad} must be in (0, {protocol.WRIST_LIMIT_RAD}]")
    self.kp, self.kd, self.ki, self.i_limit_rad, self.dt = kp, kd, ki, i_limit_rad, dt
    self.max_rate_rad_s, self.limit_rad = max_rate_rad_s, limit_rad
    self._prev_angle: float | None = None
    self._prev_t: float | None = None
    self._rate = 0.0
    self._calls = 0  # the steps taken: the untimed samples' clock
    self._prev_command: float | None = None
    self.integral_rad = 0.0
    """The integral term ``I`` (rad), within ±i_limit_rad."""

  def reset(self) -> None:
    self.pause()
    self._prev_command = None
    self.integral_rad = 0.0

  def pause(self) -> None:
    """Forgets the previous angle (no derivative kick on the next step); keeps the integral."""
    self._prev_angle, self._prev_t, self._rate = None, None, 0.0

  def _angle_rate(self, angle_rad: float, t_angle: float) -> float:
    """y' (see the class): 0 on the first sample; a sample no newer than the last keeps the
    estimate and is not stored. Bounded by the protocol's velocity limit (two samples a
    microsecond apart would make it anything)."""
    if self._prev_t is None or t_angle > self._prev_t:
      if self._prev_t is not None:
        rate = (angle_rad - self._prev_angle) / (t_angle - self._prev_t)
        lim = protocol.WRIST_VELOCITY_LIMIT_RAD_S
        self._rate = min(max(rate, -lim), lim)  # inf too; no NaN: both samples are finite
      self._prev_angle, self._prev_t = angle_rad, t_angle
    return self._rate

  def step(self, target_rad: float, angle_rad: float, t_angle: float | None = None) -> PDOutput:
    """One tick toward ``target_rad`` from ``angle_rad``, measured at ``t_angle`` (s, any clock;
    None: a new sample each call, ``dt`` apart)."""
    if not (math.isfinite(target_rad) and _plausible(angle_rad)):
      raise ValueError(
        f"PD inputs must be finite with |angle_rad| <= {protocol.WRIST_MEASURED_LIMIT_RAD}:"
        f" target_rad={target_rad}, angle_rad={angle_rad}"
      )
    if t_angle is not None and not math.isfinite(t_angle):
      raise ValueError(f"t_angle={t_angle} must be finite or None")
    self._calls += 1
    if t_angle is None:  # each call a new sample, dt after the last
      t_angle = self._calls * self.dt
    target = min(max(target_rad, -self.limit_rad), self.limit_rad)
    error = target - angle_rad
    integral = self.integral_rad
    if self.ki > 0:
      lim = self.i_limit_rad
      integral = min(max(integral + self.ki * error * self.dt, -lim), lim)
    step = self.kp * error + integral - self.kd * self._angle_rate(angle_rad, t_angle)
    max_step = self.max_rate_rad_s * self.dt
    saturated = abs(step) > max_step
    step = min(max(step, -max_step), max_step)
    command = min(max(angle_rad + step, -self.limit_rad), self.limit_rad)
    if self._prev_command is not None:  # the command's own rate
      prev = self._prev_command
      command = min(max(command, prev - max_step), prev + max_step)
    saturated |= command != angle_rad + step
    # Conditional integration: keep the new integral unless the output is saturated and the
    # error pushes further into the saturation (then it would only wind up).
    if not (saturated and error * step > 0):
      self.integral_rad = integral
    self._prev_command = command
    return PDOutput(command, (command - angle_rad) / self.dt)


class Mode(enum.StrEnum):
  RUN = "run"
  """Fresh data: the PD command goes out."""
  HOLD = "hold"
  """Something is late or invalid: the last safe command goes out, velocity 0."""
  STOP = "stop"
  """Latched fault: the stop flag goes out until ``reset``."""


class Watchdog:
  """RUN / HOLD / STOP from the ages of named data sources (feedback, marker, ...).

  A source is *late* when its newest time is more than ``hold_s`` old, or when it has never been
  seen since the watchdog was armed (first ``update`` or ``reset``). Any late source gives HOLD.
  A source older than ``stop_s`` (counting a never-seen one from the arming time, which gives the
  link ``stop_s`` to come up) or ``fault=True`` latches STOP, which holds until ``reset(now)``,
  even when every source is fresh again. Times are the caller's monotonic clock; a time that is
  None or not finite means not seen.

  ``counts``: hold (RUN -> HOLD transitions), stop (latches), reset, fault (latches caused by
  ``fault``), and ``late:<source>`` / ``stopped:<source>`` per source behind a HOLD entry / STOP.
  ``stop_reason`` names what latched the STOP.
  """

  def __init__(self, *, hold_s: float = 0.1, stop_s: float = 0.5):
    if not (math.isfinite(hold_s) and math.isfinite(stop_s) and 0 < hold_s < stop_s):
      raise ValueError(f"need 0 < hold_s < stop_s, got hold_s={hold_s}, stop_s={stop_s}")
    self.hold_s, self.stop_s = hold_s, stop_s
    self.counts: dict[str, int] = {"hold": 0, "stop": 0, "reset": 0, "fault": 0}
    self.mode = Mode.HOLD
    self.stop_reason: str | None = None
    self._armed_at: float | None = None

  def reset(self, now: float) -> None:
    """Clears a latched STOP and re-arms at ``now``."""
    self.counts["reset"] += 1
    self.mode, self.stop_reason, self._armed_at = Mode.HOLD, None, now

  def _bump(self, key: str) -> None:
    self.counts[key] = self.counts.get(key, 0) + 1

  def update(self, now: float, times: Mapping[str, float | None], *, fault: bool = False) -> Mode:
    """Returns the mode at ``now`` given each source's newest time."""
    if not math.isfinite(now):
      raise ValueError(f"now={now} must be finite")
    if self._armed_at is None:
      self._armed_at = now
    if self.mode is Mode.STOP:
      return self.mode
    late, dead = [], []
    for name, t in times.items():
      seen = t is not None and math.isfinite(t)
      if not seen or now - t > self.hold_s:
        late.append(name)
      if now - max(t if seen else -math.inf, self._armed_at) > self.stop_s:
        dead.append(name)
    if fault or dead:
      self.stop_reason = ",".join((["fault"] if fault else []) + dead)
      self._bump("stop")
      self.counts["fault"] += fault
      for name in dead:
        self._bump(f"stopped:{name}")
      self.mode = Mode.STOP
    elif late:
      if self.mode is not Mode.HOLD:
        self._bump("hold")
        for name in late:
          self._bump(f"late:{name}")
      self.mode = Mode.HOLD
    else:
      self.mode = Mode.RUN
    return self.mode


class SafeCommand(NamedTuple):
  """What ``SafetyFilter.step`` allows out this tick."""

  mode: Mode
  wrist_target_rad: float | None
  """Finite and within ±limit_rad; None only while no wrist angle has ever been known (then
  nothing may be sent but a stop)."""
  velocity_rad_s: float
  """Finite; 0 unless RUN."""
  grip: float
  """In [0, 1]."""

  @property
  def stop(self) -> bool:
    return self.mode is Mode.STOP

  def to_command(self) -> protocol.Command | None:
    """The COMMAND body to send, or None when nothing may be sent (HOLD before any angle).

    In STOP the robot ignores the target (``CommandFlag.STOP``); 0.0 stands in when unknown.
    """
    if self.wrist_target_rad is None:
      return protocol.Command(0.0, self.grip, stop=True) if self.stop else None
    return protocol.Command(self.wrist_target_rad, self.grip, stop=self.stop)


class SafetyFilter:
  """Turns the policy's wrist target into a command that is safe to send.

  Each ``step`` the watchdog judges three sources: ``feedback`` (the time of the newest feedback
  whose angle was finite), ``marker`` (newest marker estimate) and ``target`` (the last tick the
  policy gave a finite target and grip). Then:

  * RUN: the PD command toward the target; it becomes the *last safe command*.
  * HOLD: the last safe command, velocity 0; before any RUN, the last finite measured angle
    (stay where you are). The PD's derivative memory is cleared (``pause``), so resuming RUN does
    not kick; its integral term is kept, frozen while holding.
  * STOP: as HOLD, with the stop flag; latched until ``reset``.

  Bad input policy: a finite target outside ±limit is *clamped* (counted ``clamped_target``), a
  finite grip outside [0, 1] is clamped (``clamped_grip``); a non-finite target, grip or angle is
  *refused*, and so is an angle beyond ±pi (a sensor fault, not a wrist position): that tick
  HOLDs (``bad_target``, ``bad_grip``, ``bad_feedback``), and if it persists
  past ``stop_s`` the watchdog latches STOP. So no input can produce a non-finite or
  out-of-range command. A feedback fault (``fault=True``) latches STOP at once.
  ``counts`` merges the filter's counters with the watchdog's (ticks per mode: run/hold/stop
  ticks are ``tick:<mode>``).
  """

  def __init__(self, pd: PDController, watchdog: Watchdog):
    self.pd = pd
    self.watchdog = watchdog
    self._counts = dict.fromkeys(
      (
        "tick:run",
        "tick:hold",
        "tick:stop",
        "bad_target",
        "bad_grip",
        "bad_feedback",
        "clamped_target",
        "clamped_grip",
      ),
      0,
    )
    self._t_feedback: float | None = None
    self._t_target: float | None = None
    self._angle: float | None = None
    self._safe_target: float | None = None
    self._grip = 0.0

  @property
  def counts(self) -> dict[str, int]:
    return self._counts | self.watchdog.counts

  @property
  def mode(self) -> Mode:
    return self.watchdog.mode

  def reset(self, now: float) -> None:
    """Clears a latched STOP; the wrist then holds where it is until data is fresh again."""
    self.watchdog.reset(now)
    self.pd.reset()
    self._safe_target = None

  def step(
    self,
    now: float,
    *,
    target_rad: float,
    grip: float,
    angle_rad: float,
    t_feedback: float | None,
    t_marker: float | None,
    fault: bool = False,
    t_angle: float | None = None,
  ) -> SafeCommand:
    """One control tick at ``now``; ``t_feedback`` is when ``angle_rad`` was measured (caller
    clock), ``t_angle`` the same instant on a clock the derivative can difference (the robot's
    own; default ``t_feedback``, which a changing clock-offset estimate would move)."""
    limit = self.pd.limit_rad
    angle_ok = _plausible(angle_rad) and _finite(t_feedback)
    if angle_ok:
      self._angle = float(angle_rad)
      self._t_feedback = (
        t_feedback if self._t_feedback is None else max(t_feedback, self._t_feedback)
      )
    else:
      self._counts["bad_feedback"] += 1
    target_ok, grip_ok = _finite(target_rad), _finite(grip)
    self._counts["bad_target"] += not target_ok
    self._counts["bad_grip"] += not grip_ok
    if target_ok and grip_ok:
      self._t_target = now
    if target_ok and abs(target_rad) > limit:
      self._counts["clamped_target"] += 1
      target_rad = math.copysign(limit, target_rad)
    if grip_ok and not 0.0 <= grip <= 1.0:
      self._counts["clamped_grip"] += 1
      grip = min(max(grip, 0.0), 1.0)

    times = {"feedback": self._t_feedback, "marker": t_marker, "target": self._t_target}
    mode = self.watchdog.update(now, times, fault=fault)
    if mode is Mode.RUN and not (angle_ok and target_ok and grip_ok):
      mode = Mode.HOLD  # refused this tick; the watchdog escalates if it persists
    self._counts[f"tick:{mode.value}"] += 1

    if mode is Mode.RUN:
      out = self.pd.step(target_rad, angle_rad, t_feedback if t_angle is None else t_angle)
      self._safe_target, self._grip = out.command_rad, float(grip)
      return SafeCommand(mode, out.command_rad, out.velocity_rad_s, self._grip)
    self.pd.pause()
    hold = self._safe_target if self._safe_target is not None else self._angle
    if hold is not None:
      hold = min(max(hold, -limit), limit)  # a measured angle may lie beyond the command range
    return SafeCommand(mode, hold, 0.0, self._grip)


def _finite(x: float | None) -> bool:
  return x is not None and math.isfinite(x)


def _plausible(angle_rad: float) -> bool:
  return math.isfinite(angle_rad) and abs(angle_rad) <= protocol.WRIST_MEASURED_LIMIT_RAD
