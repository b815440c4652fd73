"""The rail slide's Coulomb model, driven by the wrist's measured tilt: where the object is now,
from where a late camera last saw it (docs/DEPLOY_LOOP.md, "The tilt model").

An object that rides the rail (``assets/hand.xml``: a positive wrist angle raises the palm's +y
end, so the object slides towards -y; the marker's millimetres are that y) obeys

  at rest while |tan(theta)| <= mu;
  y'' = -g sin(theta) - sign(y') mu g cos(theta) while it slides (and stops when y' reaches 0),

with one friction coefficient ``mu`` for sticking and sliding (MuJoCo's Coulomb friction) by
default; with ``ratios``, a static friction ``mu`` above the sliding one ``mu / ratio`` (the
object sticks while |tan(theta)| <= mu, then slides against mu / ratio). The
wrist's angle comes in the robot's feedback, every control tick and a few milliseconds old; the
camera's detections come a frame period plus 100 ms or more late. ``SlideModel`` integrates the
equation from the feedback for a grid of ``mu`` at once, fits ``mu`` and the rest position to
the detections by least squares, and extrapolates with the wrist held at a given angle.

The fit has one parameter besides the rest position, so a few detections of a moving object
pin it; an object seen only at rest bounds it from below (it has not broken away yet), and
``fit`` then takes a prior ``mu`` (given, or learnt from earlier trials) if the detections
allow it. Left out: the
palm's rotation (centrifugal ``omega^2 y``, well under 1 % of g sin(theta) at the policy's
0.4 rad/s) and an offset of the wrist's zero from level, which a friction fitted per trial
takes in as tan(atan(mu) +- offset), one value each way (``level_offset`` recovers both). On
the simulated robot the model fitted each of 20 trials' detections up to the grip within
0.02-0.07 mm rms (docs/DEPLOY_LOOP.md). ``fit_log`` and ``python -m regrasp_mjx.deploy.slide
LOG.csv`` refit a controller's log, trial by trial.
"""

from __future__ import annotations

import csv
import math
import os
import sys
from collections.abc import Sequence

import numpy as np

G_MM_S2 = 9810.0
MU_GRID = np.round(np.arange(0.0, 1.2 + 1e-9, 0.002), 6)
"""The friction coefficients integrated at once: 0 to 1.2 (tan(0.88) = 1.21, the wrist's limit:
an object that does not slide there never slides), in steps of 0.002 (about 2 mrad of breakaway
angle near mu = 0.3)."""
NOISE_MM = 0.1
"""The detections' noise the fit assumes by default, one standard deviation: about the simulated
robot's (its estimates 0.06-0.10 mm from the truth, median per run; the fits' residuals
0.04-0.06 mm rms, pooled per run).
At 0.2 mm a frame had to show the object 0.6 mm from rest to count as moving, and near goals
were missed late (21-26 of 30 at 15 fps / 100 ms, against 30/30 at 0.1, 0.05 and 0.03 mm;
docs/DEPLOY_LOOP.md, "The detections' noise"). A real camera's: ``python -m
regrasp_mjx.deploy.slide LOG.csv`` estimates it from a run's log."""
RATIO_STEP = 0.05
"""The static-over-sliding ratios ``ratio_grid`` spans, 1 up to a maximum, in this step."""
SUBSTEP_S = 0.005
"""The integration step between two feedback samples (at most; the wrist's angle is linear
between samples)."""


def ratio_grid(max_ratio: float) -> np.ndarray:
  """The static-over-sliding ratios from 1 to ``max_ratio`` (at least 1) in ``RATIO_STEP``s."""
  if not (math.isfinite(max_ratio) and 1.0 <= max_ratio <= 3.0):
    raise ValueError(f"max_ratio must be in [1, 3], got {max_ratio}")
  return np.round(1.0 + RATIO_STEP * np.arange(round((max_ratio - 1.0) / RATIO_STEP) + 1), 6)


def _step(s, v, theta: float, h: float, mus, mus_slide):
  """Advances positions ``s`` and velocities ``v`` (one per ``mus``) by ``h`` seconds at the
  constant angle ``theta``: a slide decelerates to rest (against its sliding friction
  ``mus_slide``) and stays there; a rest breaks away when the drive beats its static friction
  ``mus``."""
  drive = -G_MM_S2 * math.sin(theta)
  g_cos = G_MM_S2 * math.cos(theta)
  fric = mus_slide * g_cos
  moving = v != 0.0
  a = np.where(moving, drive - np.sign(v) * fric, 0.0)
  breaks = ~moving & (abs(drive) > mus * g_cos)
  a = np.where(breaks, drive - math.copysign(1.0, drive) * fric, a)
  v_new = v + a * h
  stops = moving & (v_new * v < 0.0)
  dt = np.where(stops, -v / np.where(stops, a, 1.0), h)
  return s + v * dt + 0.5 * a * dt * dt, np.where(stops, 0.0, v_new)


def advance(
  s: float, v: float, theta: float, h: float, mu: float, mu_slide: float | None = None
) -> tuple[float, float]:
  """One object's (position, velocity) ``h`` seconds on at the constant angle ``theta``: in
  closed form, a slide that stops within ``h`` then rests or breaks away the other way.
  ``mu`` is the static friction, ``mu_slide`` the sliding one (None: ``mu``)."""
  drive = -G_MM_S2 * math.sin(theta)
  fric = (mu if mu_slide is None else mu_slide) * G_MM_S2 * math.cos(theta)
  stick = mu * G_MM_S2 * math.cos(theta)
  for _ in range(2):
    if h <= 0:
      break
    if v == 0.0:
      if abs(drive) <= stick:
        return s, 0.0
      a = drive - math.copysign(fric, drive)
      return s + 0.5 * a * h * h, a * h
    a = drive - math.copysign(fric, v)
    if a * v < 0 and -v / a < h:  # decelerates to rest within h
      t_stop = -v / a
      s, v, h = s + 0.5 * v * t_stop, 0.0, h - t_stop
      continue
    return s + v * h + 0.5 * a * h * h, v + a * h
  return s, v


class SlideModel:
  """Integrates the slide for every candidate friction from the wrist's angle (``add_tilt``)
  and fits the camera's detections (``add_detection``) with ``fit``; ``predict`` extrapolates
  one of them.

  ``noise_mm``: the detections' noise, one standard deviation. ``fit`` keeps the candidates
  whose sum of squared residuals is within 9 noise variances of the best (a 3-sigma interval
  for one parameter). The candidates: each static friction of ``mus`` (ascending) with each
  static-over-sliding ratio of ``ratios`` (``ratio_grid``; the default, 1 alone, is one
  friction for both), ``mus[i]`` and ``mus_slide[i]`` for candidate ``i``, the ratios
  innermost, so the static frictions stay in ascending order.
  """

  def __init__(
    self,
    noise_mm: float = NOISE_MM,
    mus: np.ndarray = MU_GRID,
    substep_s: float = SUBSTEP_S,
    ratios: np.ndarray = (1.0,),
  ):
    if not (math.isfinite(noise_mm) and noise_mm > 0):
      raise ValueError(f"noise_mm must be finite and > 0, got {noise_mm}")
    ratios = np.asarray(ratios, np.float64)
    if ratios.ndim != 1 or not ratios.size or not np.all(ratios >= 1.0):
      raise ValueError(f"ratios must be static over sliding frictions, each >= 1, got {ratios}")
    self.noise_mm = noise_mm
    mus = np.asarray(mus, np.float64)
    self.ratios = ratios
    self.mus = np.repeat(mus, ratios.size)
    self.ratio = np.tile(ratios, mus.size)
    self.mus_slide = self.mus / self.ratio  # exactly mus at ratio 1
    self.substep_s = substep_s
    self.reset()

  def reset(self) -> None:
    """A new trial: no wrist history, no detections; the object at rest."""
    m = self.mus.size
    self._t: list[float] = []
    self._theta: list[float] = []
    self._s: list[np.ndarray] = []
    self._v: list[np.ndarray] = []
    self._pending: list[tuple[float, float]] = []
    self.n = 0
    self._sp = self._spp = 0.0
    self._ss, self._sss, self._sps = np.zeros(m), np.zeros(m), np.zeros(m)

  @property
  def t_last(self) -> float:
    """The newest wrist sample's time (-inf before the first)."""
    return self._t[-1] if self._t else -math.inf

  def add_tilt(self, t: float, theta: float) -> None:
    """The wrist's measured angle ``theta`` (rad) at time ``t``; samples not newer than the last
    (a reordered datagram) and non-finite ones are ignored."""
    if not (math.isfinite(t) and math.isfinite(theta)) or t <= self.t_last:
      return
    if not self._t:
      z = np.zeros(self.mus.size)
      self._t, self._theta, self._s, self._v = [t], [theta], [z], [z]
      self._flush()
      return
    t0, th0 = self._t[-1], self._theta[-1]
    s, v = self._s[-1], self._v[-1]
    n = max(1, math.ceil((t - t0) / self.substep_s - 1e-9))
    h = (t - t0) / n
    for k in range(n):
      s, v = _step(s, v, th0 + (theta - th0) * (k + 0.5) / n, h, self.mus, self.mus_slide)
    self._t.append(t)
    self._theta.append(theta)
    self._s.append(s)
    self._v.append(v)
    self._flush()

  def _at(self, t: float) -> np.ndarray:
    """Every candidate's position at ``t`` (within the history: quadratic between samples, from
    the velocities at both ends; before the first sample, at rest)."""
    i = int(np.searchsorted(self._t, t, side="right")) - 1
    if i < 0:
      return np.zeros(self.mus.size)
    if i == len(self._t) - 1:
      return self._s[i]
    h = self._t[i + 1] - self._t[i]
    tau = t - self._t[i]
    return self._s[i] + self._v[i] * tau + (self._v[i + 1] - self._v[i]) * (tau * tau / (2 * h))

  def add_detection(self, t: float, pos_mm: float) -> None:
    """The camera saw the object at ``pos_mm`` at time ``t``; a detection newer than the wrist's
    history waits for the history to reach it."""
    if math.isfinite(t) and math.isfinite(pos_mm):
      self._pending.append((t, pos_mm))
      self._flush()

  def _flush(self) -> None:
    keep = []
    for t, p in self._pending:
      if t > self.t_last:
        keep.append((t, p))
        continue
      s = self._at(t)
      self.n += 1
      self._sp += p
      self._spp += p * p
      self._ss += s
      self._sss += s * s
      self._sps += p * s
    self._pending = keep

  def sse(self) -> np.ndarray:
    """Each candidate's sum of squared residuals, its rest position fitted."""
    n = max(self.n, 1)
    return (self._spp - 2 * self._sps + self._sss) - (self._sp - self._ss) ** 2 / n

  def _interval(self) -> tuple[int, np.ndarray]:
    """The best candidate and the mask of those the detections allow (within 9 noise variances
    of the best), from one evaluation of ``sse``."""
    e = self.sse()
    best = int(np.argmin(e))
    return best, e <= e[best] + 9.0 * self.noise_mm**2

  def consistent(self) -> np.ndarray:
    """The candidates the detections allow: within 9 noise variances of the best."""
    return self._interval()[1]

  def fit(self, prior: float | None = None, prior_ratio: float = 1.0) -> int | None:
    """The index into ``mus`` to predict with, or None when the detections cannot say.

    The stickiest candidate ruled out (the object was seen to move): the best. Otherwise the
    object may still be at rest, and every candidate from ``lower_bound()`` up is as good:
    ``prior`` (the nearest candidate) if it is among them, else None (it would have moved under
    the prior, and nothing says when it will). ``prior`` is a static friction, with
    ``prior_ratio`` (the nearest of ``ratios``) its sliding one's."""
    if self.n == 0:
      return None
    best, ok = self._interval()
    if not ok[-1]:
      return best
    if prior is None:
      return None
    j = int(np.argmin(np.abs(self.ratios - prior_ratio)))
    i = int(np.argmin(np.abs(self.mus[j :: self.ratios.size] - prior))) * self.ratios.size + j
    return i if i >= self._lower_index(ok) else None

  def _lower_index(self, ok: np.ndarray) -> int:
    bad = np.flatnonzero(~ok)
    return int(bad[-1]) + 1 if bad.size else 0

  def identified(self) -> float | None:
    """The static friction if the detections pin it (the object was seen to move), else
    None (``identified_index`` for the candidate, and so its sliding friction)."""
    i = self.identified_index()
    return None if i is None else float(self.mus[i])

  def identified_index(self) -> int | None:
    """The best candidate if the detections pin it (the object was seen to move), else None."""
    if self.n == 0:
      return None
    best, ok = self._interval()
    return None if ok[-1] else best

  def lower_bound(self) -> float:
    """The smallest ``mu`` from which on every candidate fits (0 without detections): the
    object had not slid by its last detection at rest."""
    if self.n == 0:
      return 0.0
    return float(self.mus[min(self._lower_index(self.consistent()), self.mus.size - 1)])

  def rest_mm(self, i: int) -> float:
    """Candidate ``i``'s fitted rest position."""
    return (self._sp - self._ss[i]) / max(self.n, 1)

  def predict(self, i: int, t: float, theta_now: float, t_end: float) -> tuple[float, float]:
    """Candidate ``i``'s (position, velocity) at ``t_end``: integrated from the last wrist sample
    to ``t`` with the angle going linearly to ``theta_now``, then held at ``theta_now``."""
    mu, mu_slide = float(self.mus[i]), float(self.mus_slide[i])
    s, v = float(self._s[-1][i]), float(self._v[-1][i])
    t0, th0 = self._t[-1], self._theta[-1]
    if t > t0:
      s, v = advance(s, v, 0.5 * (th0 + theta_now), t - t0, mu, mu_slide)
    s, v = advance(s, v, theta_now, t_end - max(t, t0), mu, mu_slide)
    return self.rest_mm(i) + s, v


# ---------------------------------------------------------------------------------------------
# A controller's log: the friction each trial's detections pin.

LOG_NEEDS = ("trial", "t_s", "phase", "wrist_rad", "feedback_age_s", "marker_mm", "marker_age_s")


def _float(row: dict, key: str) -> float:
  try:
    return float(row[key])
  except (TypeError, ValueError):
    return math.nan


def fit_log(
  path: str | os.PathLike, noise_mm: float = NOISE_MM, ratio_max: float = 1.0
) -> list[dict]:
  """Per trial of a controller's ``--log`` CSV (any grip model): the slide fitted to the trial's
  detections captured before its grip command, from the wrist angles its ticks logged.

  Each dict: ``trial``, ``detections``, ``friction`` (the static one; None when the detections
  never showed the object moving), ``ratio`` (static over sliding, of
  ``ratio_grid(ratio_max)``), ``sliding`` (the sliding friction), ``breakaway_rad`` (atan of the
  static one), ``lower_bound`` (the least friction they allow), ``rest_mm`` and ``rms_mm`` (the
  fit's), ``sse_mm2`` (its sum of squared residuals), ``parameters`` (how many the fit chose:
  friction and rest, and the ratio when ``ratio_max`` > 1), ``direction`` (1.0: it slid towards +y,
  -1.0: towards -y; None, like those from ``ratio`` on but ``lower_bound``, when the friction
  is). Raises ``ValueError`` naming the file when it is not
  such a log."""
  try:
    with open(path, newline="") as f:
      rows = list(csv.DictReader(f))
  except (OSError, UnicodeDecodeError, csv.Error) as e:
    raise ValueError(f"{path}: cannot read it as a CSV log: {e}") from None
  if not rows:
    raise ValueError(f"{path}: no rows (expected a controller's --log CSV)")
  missing = [k for k in LOG_NEEDS if k not in rows[0]]
  if missing:
    raise ValueError(f"{path}: not a controller's --log CSV (no column {', '.join(missing)})")
  trials: dict[str, list[dict]] = {}
  for r in rows:
    trials.setdefault(r["trial"], []).append(r)
  out = []
  for trial, rs in trials.items():
    model = SlideModel(noise_mm, ratios=ratio_grid(ratio_max))
    t_grip = min((_float(r, "t_s") for r in rs if r["phase"] == "grip"), default=math.inf)
    t_seen, last = -math.inf, math.nan
    for r in rs:
      t = _float(r, "t_s")
      model.add_tilt(t - _float(r, "feedback_age_s"), _float(r, "wrist_rad"))
      td = t - _float(r, "marker_age_s")
      if math.isfinite(td) and t_seen < td < t_grip:
        t_seen, last = td, _float(r, "marker_mm")
        model.add_detection(td, last)
    i = model.identified_index()
    mu = None if i is None else float(model.mus[i])
    sse = max(float(model.sse()[i]), 0.0) if i is not None else None
    rest = model.rest_mm(i) if i is not None else None
    out.append(
      {
        "trial": int(trial) if trial.isdigit() else trial,
        "detections": model.n,
        "friction": mu,
        "ratio": float(model.ratio[i]) if i is not None else None,
        "sliding": float(model.mus_slide[i]) if i is not None else None,
        "breakaway_rad": math.atan(mu) if mu is not None else None,
        "lower_bound": model.lower_bound(),
        "rest_mm": rest,
        "rms_mm": math.sqrt(sse / model.n) if sse is not None else None,
        "direction": (1.0 if last > rest else -1.0) if rest is not None else None,
        "sse_mm2": sse,
        "parameters": 3 if model.ratios.size > 1 else 2,
      }
    )
  return out


def level_offset(mu_pos: float, mu_neg: float) -> tuple[float, float]:
  """(offset, friction) of a wrist whose zero is off level, from the frictions the slides
  towards +y and -y seemed to have: a palm at ``offset`` rad when the wrist reads 0 breaks the
  object away towards +y at a reading of -(atan(mu) + offset) and towards -y at atan(mu) -
  offset (a positive angle slides it towards -y), so ``mu_pos`` = tan(atan(mu) + offset) and
  ``mu_neg`` = tan(atan(mu) - offset)."""
  a_pos, a_neg = math.atan(mu_pos), math.atan(mu_neg)
  return 0.5 * (a_pos - a_neg), math.tan(0.5 * (a_pos + a_neg))


def pooled_noise_mm(fits: Sequence[dict]) -> float | None:
  """The detections' noise, one standard deviation, from ``fit_log``'s trials that pinned the
  friction: their residuals pooled, less the parameters each trial's fit chose (friction and
  rest, and the static ratio when it was fitted). None when no trial left a degree of freedom."""
  sse = sum(f["sse_mm2"] for f in fits if f["friction"] is not None)
  dof = sum(f["detections"] - f["parameters"] for f in fits if f["friction"] is not None)
  return math.sqrt(sse / dof) if dof > 0 else None


def main(argv: Sequence[str] | None = None) -> int:
  """``python -m regrasp_mjx.deploy.slide LOG.csv``: each trial's fitted friction, their
  median as the controller's ``--slide-friction``, and the detections' noise as its
  ``--slide-noise-mm``."""
  from regrasp_mjx.cmdline import Parser  # usage errors as one line

  p = Parser(
    prog="python -m regrasp_mjx.deploy.slide",
    description="The rail's friction, fitted per trial to a controller's --log CSV.",
  )
  p.add_argument("log", help="the controller's --log CSV")
  p.add_argument(
    "--noise-mm",
    type=float,
    default=NOISE_MM,
    help="the detections' noise the fit assumes, 1 sd (the controller's --slide-noise-mm)",
  )
  p.add_argument(
    "--ratio-max",
    type=float,
    default=1.0,
    help="fit a static friction above the sliding one, up to this ratio (the controller's "
    "--slide-ratio-max; default 1: one friction)",
  )
  args = p.parse_args(argv)
  if not (math.isfinite(args.noise_mm) and args.noise_mm > 0):
    print(f"error: --noise-mm must be finite and > 0, got {args.noise_mm}", file=sys.stderr)
    return 2
  if not (math.isfinite(args.ratio_max) and 1.0 <= args.ratio_max <= 3.0):
    print(f"error: --ratio-max must be in [1, 3], got {args.ratio_max}", file=sys.stderr)
    return 2
  try:
    results = fit_log(args.log, args.noise_mm, args.ratio_max)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  for r in results:
    if r["friction"] is None:
      print(
        f"trial {r['trial']}: not seen moving before the grip ({r['detections']} detections); "
        f"friction at least {r['lower_bound']:.3f}"
      )
    else:
      two = f", sliding {r['sliding']:.3f} (ratio {r['ratio']:.2f})" if args.ratio_max > 1 else ""
      print(
        f"trial {r['trial']}: friction {r['friction']:.3f}{two} (breakaway at "
        f"{r['breakaway_rad']:.3f} rad), rest {r['rest_mm']:+.2f} mm, rms {r['rms_mm']:.2f} mm "
        f"over {r['detections']} detections"
      )
  mus = [r["friction"] for r in results if r["friction"] is not None]
  if mus:
    print(
      f"{len(mus)} of {len(results)} trials pinned it: median {np.median(mus):.3f} "
      f"(range {min(mus):.3f}-{max(mus):.3f}); --slide-friction {np.median(mus):.3f}"
      + (
        f" --slide-ratio {np.median([r['ratio'] for r in results if r['ratio'] is not None]):.2f}"
        if args.ratio_max > 1
        else ""
      )
    )
    ways = {
      d: [r["friction"] for r in results if r["friction"] is not None and r["direction"] == d]
      for d in (1.0, -1.0)
    }
    if ways[1.0] and ways[-1.0]:
      mu_pos, mu_neg = float(np.median(ways[1.0])), float(np.median(ways[-1.0]))
      off, mu = level_offset(mu_pos, mu_neg)
      print(
        f"towards +y: median {mu_pos:.3f} ({len(ways[1.0])} trials); towards -y: median "
        f"{mu_neg:.3f} ({len(ways[-1.0])}): the wrist's zero {off:+.3f} rad off level (the "
        f"palm's angle when it reads 0), friction {mu:.3f} at level (--slide-learn learns "
        "each way apart)"
      )
    noise = pooled_noise_mm(results)
    if noise is not None:
      # Above the noise assumed, the fit's interval was too narrow for these detections.
      print(
        f"detections' noise about the fits: {noise:.3f} mm rms (pooled); --slide-noise-mm "
        f"{max(noise, 0.001):.3f}"
        + (
          f" (above the --noise-mm {args.noise_mm:g} assumed: refit with it)"
          if noise > args.noise_mm
          else ""
        )
      )
  else:
    print(f"none of {len(results)} trials showed the object moving before its grip")
  return 0


if __name__ == "__main__":
  sys.exit(main())
