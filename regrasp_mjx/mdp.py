"""The paper's MDP as array arithmetic shared by the MJX environment and the MuJoCo C twin.

Every function takes the array module ``xp`` (``jax.numpy`` or ``numpy``) so that both
simulators compute actions, rewards, terminations, observations and the domain-randomized
model parameters through one code path. Nothing here imports jax.

Symbols of the paper: W_p wrist angle (rad), O_p object position along the rail (mm), G_p goal
position (mm), R_p = |O_p - G_p| (the paper's text defines R_p as "the absolute distance between
W_p and C_p", which mixes an angle and a position; we read it as the object's distance to the
goal, the only distance its reward and done condition use), Gamma dropped.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from regrasp_mjx import assets
from regrasp_mjx.config import EnvConfig

# Action 0 holds, 1 adds +wrist_step, 2 adds -wrist_step to the wrist target (the paper's A).
ACTION_SIGNS = np.array([0.0, 1.0, -1.0], dtype=np.float32)
# Finger servo targets (slide joint qpos, m): open leaves a 9 mm gap above the tallest object;
# closed lies below the palm so that the 8 N force limit, not a position, sets the clamp.
FINGER_OPEN = 0.0
FINGER_CLOSED = -0.05
# Static above sliding friction (EnvConfig.static_friction_ratio_range, simrobot's
# --static-friction-ratio): MuJoCo's contact has one Coulomb coefficient, so the object's is
# switched per physics step between the static one (sticking) and the sliding one.
SLIP_MM_S = 1.0
"""A sticking object faster than this along the rail has broken away and slides against the
sliding friction (resting on a tilted palm, the soft contact lets it creep at 0.01-0.05 mm/s)."""
STICK_MM_S = 0.2
"""A sliding object slower than this sticks again: below ``SLIP_MM_S``, so the two do not
chatter."""


def configured_model(cfg: EnvConfig, ls_iterations: int):
  """The object's MuJoCo model with cfg's timestep and solver settings (MJX and C twin)."""
  m = assets.load_model(cfg.object, cfg.palm)
  m.opt.timestep = cfg.sim_dt
  m.opt.iterations = cfg.solver_iterations
  m.opt.ls_iterations = ls_iterations
  m.opt.tolerance = cfg.solver_tolerance
  return m


class ModelIds(NamedTuple):
  """Indices into the MuJoCo model, looked up by name once."""

  wrist_qpos: int
  wrist_dof: int
  object_y_qpos: int
  object_y_dof: int
  object_z_qpos: int
  object_dofs: tuple[int, ...]
  object_body: int
  object_geoms: tuple[int, ...]
  ancestor_bodies: tuple[int, ...]
  wrist_act: int
  finger_act: int


def model_ids(m) -> ModelIds:
  """Looks up the named joints, bodies, geoms and actuators of a loaded model."""
  obj = m.body("object").id
  ancestors, b = [], int(m.body_parentid[obj])
  while b > 0:
    ancestors.append(b)
    b = int(m.body_parentid[b])
  oy, oz = m.joint("object_y"), m.joint("object_z")
  return ModelIds(
    wrist_qpos=int(m.jnt_qposadr[m.joint("wrist").id]),
    wrist_dof=int(m.jnt_dofadr[m.joint("wrist").id]),
    object_y_qpos=int(m.jnt_qposadr[oy.id]),
    object_y_dof=int(m.jnt_dofadr[oy.id]),
    object_z_qpos=int(m.jnt_qposadr[oz.id]),
    object_dofs=(int(m.jnt_dofadr[oy.id]), int(m.jnt_dofadr[oz.id])),
    object_body=int(obj),
    object_geoms=tuple(int(g) for g in np.flatnonzero(m.geom_bodyid == obj)),
    ancestor_bodies=tuple(ancestors),
    wrist_act=int(m.actuator("wrist").id),
    finger_act=int(m.actuator("finger").id),
  )


def apply_action(wrist_target, action, cfg: EnvConfig, xp: Any = np):
  """New wrist target: the paper's 0.01 rad steps, clipped to +-wrist_limit_rad."""
  step = xp.asarray(ACTION_SIGNS)[action] * cfg.wrist_step_rad
  return xp.clip(wrist_target + step, -cfg.wrist_limit_rad, cfg.wrist_limit_rad)


def finger_target(gripped, grip_steps, cfg: EnvConfig, xp: Any = np):
  """Finger servo target: open until the grip, then a ramp to closed after the latency."""
  t = grip_steps * cfg.ctrl_dt - cfg.grip_latency_s
  frac = xp.clip(t / max(cfg.grip_close_s, 1e-9), 0.0, 1.0)
  frac = xp.where(gripped, frac, 0.0)
  return FINGER_OPEN + frac * (FINGER_CLOSED - FINGER_OPEN)


def sample_goal(u_side, u_mag, cfg: EnvConfig, xp: Any = np):
  """Goal G_p in mm from two uniforms in [0, 1): a side, then a magnitude in [min, max]."""
  side = xp.where(u_side < 0.5, -1.0, 1.0)
  return side * (cfg.goal_min_mm + u_mag * (cfg.goal_max_mm - cfg.goal_min_mm))


class Outcome(NamedTuple):
  """What one control step decided; arrays of matching shape."""

  distance_mm: Any
  dropped: Any
  grip_now: Any
  gripped: Any
  grip_steps: Any
  reward: Any
  terminal: Any
  truncated: Any
  success: Any
  shaping: Any
  """The tilt-shaping part of ``reward`` (0 when cfg.tilt_shaping is 0)."""


def shaping_potential(wrist_target, obj_mm, goal_mm, cfg: EnvConfig, xp: Any = np):
  """Phi = k * W_target * d: positive while the wrist tilts the object's way downhill to the goal.

  A positive wrist angle slides the object towards -y, so d = -sign(G_p - O_p).
  """
  toward = xp.where(goal_mm - obj_mm >= 0, -1.0, 1.0)
  return cfg.tilt_shaping * wrist_target * toward


def outcome(
  obj_mm,
  goal_mm,
  gripped,
  grip_steps,
  step,
  cfg: EnvConfig,
  xp: Any = np,
  *,
  prev_obj_mm=0.0,
  prev_wrist_target=0.0,
  wrist_target=0.0,
) -> Outcome:
  """Reward, grip and termination after a control step.

  ``step`` counts control steps taken in the episode including this one, ``gripped`` and
  ``grip_steps`` are the values before it. Reward = -(1 - Gamma)|O_p - G_p| - lambda Gamma, plus
  the shaping term gamma_s Phi(s') - Phi(s) when cfg.tilt_shaping > 0 (the ``prev_*`` and
  ``wrist_target`` arguments are the state before and after the step; unused otherwise).
  """
  distance = xp.abs(obj_mm - goal_mm)
  dropped = (distance > cfg.drop_distance_mm) | (xp.abs(obj_mm) > cfg.support_mm)
  reached = distance <= cfg.grip_radius_mm
  grip_now = reached & ~gripped & ~dropped
  grip_steps = xp.where(gripped, grip_steps + 1, 0)
  now_gripped = gripped | grip_now
  fdrop = dropped.astype(distance.dtype) if hasattr(dropped, "astype") else float(dropped)
  reward = -(1.0 - fdrop) * distance - cfg.drop_penalty * fdrop
  if cfg.success_after_grip:
    settled = gripped & (grip_steps >= cfg.settle_steps)
    terminal = dropped | settled
    success = settled & reached & ~dropped
  else:
    terminal = dropped | grip_now
    success = grip_now
  truncated = (step >= cfg.episode_steps) & ~terminal
  shaping = 0.0
  if cfg.tilt_shaping > 0:  # static: the paper's reward holds no shaping ops
    phi0 = shaping_potential(prev_wrist_target, prev_obj_mm, goal_mm, cfg, xp)
    phi1 = shaping_potential(wrist_target, obj_mm, goal_mm, cfg, xp)
    if cfg.shaping_exact:
      phi1 = xp.where(terminal, 0.0, phi1)
    shaping = cfg.shaping_discount * phi1 - phi0
  return Outcome(
    distance,
    dropped,
    grip_now,
    now_gripped,
    grip_steps,
    reward + shaping,
    terminal,
    truncated,
    success,
    shaping,
  )


def observation(wrist_rad, obj_mm, goal_mm, obj_vel_mm_s, wrist_vel, cfg: EnvConfig, xp: Any = np):
  """The observation [W_p, O_p, G_p, R_p] (+ velocities when cfg.obs_velocities)."""
  parts = [wrist_rad, obj_mm, goal_mm, xp.abs(obj_mm - goal_mm)]
  if cfg.obs_velocities:
    parts += [obj_vel_mm_s, wrist_vel]
  return xp.stack([xp.asarray(p, dtype=xp.float32) for p in parts], axis=-1)


class PhysicsParams(NamedTuple):
  """The model fields that domain randomization changes."""

  geom_friction: Any
  body_mass: Any
  body_inertia: Any
  body_subtreemass: Any
  body_invweight0: Any
  dof_invweight0: Any


def stick_or_slip(sticking, obj_vel_mm_s, xp: Any = np):
  """Whether the object sticks in the next physics step: a sticking one until it moves faster
  than ``SLIP_MM_S``, a sliding one from when it slows below ``STICK_MM_S``."""
  v = xp.abs(obj_vel_mm_s)
  return xp.where(sticking, v <= SLIP_MM_S, v < STICK_MM_S)


def base_params(m) -> PhysicsParams:
  """The nominal values of the randomized fields, from a MuJoCo or MJX model."""
  return PhysicsParams(*(np.array(getattr(m, f), dtype=np.float32) for f in PhysicsParams._fields))


def randomize(base: PhysicsParams, ids: ModelIds, friction, mass_g, xp: Any = np):
  """Model fields for one object friction and mass.

  Friction is set on the object's geoms: MuJoCo takes the larger coefficient of a contact's two
  geoms, and the palm's is 0, so the object's value is the object-palm Coulomb coefficient (the
  fingertips' 1.0 still grips). Mass scales the inertia with it, so the centre of mass and the
  radii of gyration stay and the physics stays consistent; the object's inverse weights (the
  translational part of ``body_invweight0``, which sets the contacts' softness, and its slide
  dofs' ``dof_invweight0``) scale as ``mj_setConst`` would set them, and the subtree masses of
  its ancestors below the world follow. Not recomputed: the wrist dof's ``dof_invweight0`` (the
  softness of the wrist's joint limit only; 94.6 where ``mj_setConst`` gives 63.7 at 2 kg:
  ``bench/experiments/env_limits.py``), the
  world's subtree mass, and the rotational part of ``body_invweight0``, which condim-3 contacts
  do not read.
  """
  obj, geoms = ids.object_body, np.array(ids.object_geoms)
  m0 = base.body_mass[obj]
  scale = mass_g / 1000.0 / m0
  friction_arr = xp.asarray(base.geom_friction)
  body_mass = xp.asarray(base.body_mass)
  if xp is np:
    friction_arr = friction_arr.copy()
    friction_arr[geoms, 0] = friction
    body_mass = body_mass.copy()
    body_mass[obj] = m0 * scale
    inertia = base.body_inertia.copy()
    inertia[obj] = base.body_inertia[obj] * scale
    subtree = base.body_subtreemass.copy()
    subtree[[obj, *ids.ancestor_bodies]] += m0 * scale - m0
    invw = base.body_invweight0.copy()
    invw[obj] = base.body_invweight0[obj] / scale
    dof_invw = base.dof_invweight0.copy()
    dof_invw[list(ids.object_dofs)] = base.dof_invweight0[list(ids.object_dofs)] / scale
  else:
    friction_arr = friction_arr.at[geoms, 0].set(friction)
    body_mass = body_mass.at[obj].set(m0 * scale)
    inertia = xp.asarray(base.body_inertia).at[obj].multiply(scale)
    subtree = (
      xp.asarray(base.body_subtreemass)
      .at[np.array([obj, *ids.ancestor_bodies])]
      .add(m0 * scale - m0)
    )
    invw = xp.asarray(base.body_invweight0).at[obj].divide(scale)
    dof_invw = xp.asarray(base.dof_invweight0).at[np.array(ids.object_dofs)].divide(scale)
  return PhysicsParams(friction_arr, body_mass, inertia, subtree, invw, dof_invw)
