"""The scripted expert: the role of the paper's data-glove operator.

An operator watches the object and tilts the wrist: towards the goal while the object sticks,
holds the tilt once it slides, and tilts back whenever it slides faster than a braking profile
allows, v_max(s) = min(max_speed, sqrt(2 a_brake (s - offset))) at remaining distance s, so that
it creeps into the grip window instead of shooting through it. Holding (rather than tilting
further) once the object moves matters: the wrist servo lags its target, and every extra 0.01 rad
past the friction angle adds about 0.1 m/s^2 of acceleration that the wrist needs several steps to
take back. The expert sees what the operator sees (object position and velocity, goal) and
nothing of the friction or the mass. Array arithmetic only (``xp`` is numpy or jax.numpy), so it
drives the MJX batch and the MuJoCo C twin alike.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExpertConfig:
  """Gains of the braking-profile controller (tuned on the MuJoCo C twin, mu 0.1-0.5)."""

  brake_mm_s2: float = 200.0
  """Deceleration the braking profile assumes (mm/s^2)."""
  offset_mm: float = 4.0
  """The allowed speed reaches zero this far from the goal."""
  max_speed_mm_s: float = 60.0
  """Cap on the allowed approach speed."""
  band_mm_s: float = 5.0
  """Tolerance above the allowed speed before tilting back."""
  stuck_mm_s: float = 3.0
  """Below this speed towards the goal the object counts as stuck: tilt further."""


def expert_action(obj_mm, goal_mm, obj_vel_mm_s, cfg: ExpertConfig = ExpertConfig(), xp: Any = np):
  """The expert's discrete action (0 hold, 1 +0.01 rad, 2 -0.01 rad) for each environment."""
  error = goal_mm - obj_mm
  side = xp.where(error >= 0, 1.0, -1.0)
  # A positive wrist angle slides the object towards -y: "tilt towards the goal" is action 2
  # for a goal at +y and action 1 for a goal at -y.
  speed = side * obj_vel_mm_s
  remaining = xp.maximum(xp.abs(error) - cfg.offset_mm, 0.0)
  allowed = xp.minimum(cfg.max_speed_mm_s, xp.sqrt(2.0 * cfg.brake_mm_s2 * remaining))
  too_fast = speed > allowed + cfg.band_mm_s
  stuck = (speed < cfg.stuck_mm_s) & (xp.abs(error) > cfg.offset_mm)
  more = xp.where(side > 0, 2, 1)
  back = xp.where(side > 0, 1, 2)
  return xp.where(too_fast, back, xp.where(stuck, more, 0)).astype(xp.int32)
