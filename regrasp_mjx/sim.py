"""The MuJoCo C (CPU) twin of the MJX environment: same assets, same MDP code (``mdp.py``).

One environment, stepped by ``mujoco.mj_step``; used by the deployment's simulated robot, by
demonstration recording and teleoperation, and by the test that MJX and MuJoCo C agree on a
trajectory. Imports numpy and mujoco only (no jax). MuJoCo C's Newton solver needs more
line-search iterations than MJX to stay stable with these contacts, so it uses
``cfg.c_ls_iterations``.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from regrasp_mjx import mdp
from regrasp_mjx.config import EnvConfig


@dataclasses.dataclass
class StepResult:
  """What one control step returns."""

  obs: np.ndarray
  reward: float
  done: bool
  success: bool
  dropped: bool
  truncated: bool
  nonfinite: bool
  distance_mm: float


_DIVERGED = (
  mujoco.mjtWarning.mjWARN_BADQPOS,
  mujoco.mjtWarning.mjWARN_BADQVEL,
  mujoco.mjtWarning.mjWARN_BADQACC,
)
"""The warnings MuJoCo counts when it resets a diverged state (``RegraspSim.diverged``)."""


class RegraspSim:
  """The paper's MDP on MuJoCo C; ``reset`` then ``step(action)`` like the MJX env."""

  def __init__(self, cfg: EnvConfig | None = None, seed: int = 0):
    self.cfg = cfg = cfg or EnvConfig()
    m = mdp.configured_model(cfg, cfg.c_ls_iterations)
    self.m = m
    self.d = mujoco.MjData(m)
    self.ids = mdp.model_ids(m)
    self._base = mdp.base_params(m)
    self.rng = np.random.default_rng(seed)
    self.reset()

  def reset(
    self, goal_mm: float | None = None, friction: float | None = None, mass_g: float | None = None
  ) -> np.ndarray:
    """Starts an episode (object at the palm centre, wrist level); returns the observation."""
    cfg, rng = self.cfg, self.rng
    u = rng.uniform(size=2)
    self.goal_mm = float(mdp.sample_goal(u[0], u[1], cfg) if goal_mm is None else goal_mm)
    lo, hi = cfg.friction_bounds
    self.friction = float(rng.uniform(lo, hi) if friction is None else friction)
    lo, hi = cfg.mass_bounds_g
    self.mass_g = float(rng.uniform(lo, hi) if mass_g is None else mass_g)
    lo, hi = cfg.static_ratio_bounds
    # Drawn only from a range, so that without one the other draws stay as they were.
    self.static_ratio = float(rng.uniform(lo, hi)) if hi > lo else float(lo)
    self.sticking = True
    params = mdp.randomize(self._base, self.ids, self.friction, self.mass_g, np)
    for name, value in params._asdict().items():
      getattr(self.m, name)[:] = value
    mujoco.mj_resetData(self.m, self.d)
    self.wrist_target = 0.0
    self.step_count = 0
    self.gripped = False
    self.grip_steps = 0
    self.grip_pos_mm = 0.0
    mujoco.mj_forward(self.m, self.d)
    self._meas = [self._measure()] * (cfg.obs_delay_steps + 1)
    return self.observation()

  @property
  def diverged(self) -> bool:
    """Whether the physics went non-finite since the episode's reset. MuJoCo's C step resets a
    state with a NaN, infinite or huge qpos, qvel or qacc to the model's initial one and counts
    a warning (``mjWARN_BADQPOS/QVEL/QACC``), so the state itself stays finite: the object
    would be back at the palm's centre and the episode go on. ``step`` ends the episode as
    non-finite instead, as the MJX environment does."""
    return any(self.d.warning[int(w)].number > 0 for w in _DIVERGED)

  @property
  def finite(self) -> bool:
    """The physics state is finite and was not reset by MuJoCo for diverging (``diverged``)."""
    d = self.d
    return bool(np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()) and not self.diverged

  @property
  def object_mm(self) -> float:
    """True O_p in mm."""
    return float(self.d.qpos[self.ids.object_y_qpos] * 1000.0)

  @property
  def object_vel_mm_s(self) -> float:
    return float(self.d.qvel[self.ids.object_y_dof] * 1000.0)

  @property
  def wrist_rad(self) -> float:
    return float(self.d.qpos[self.ids.wrist_qpos])

  def _measure(self) -> np.ndarray:
    n = self.rng.standard_normal(2) if (self.cfg.obs_noise_mm or self.cfg.obs_noise_rad) else (0, 0)
    m = np.array(
      [
        self.wrist_rad + self.cfg.obs_noise_rad * n[0],
        self.object_mm + self.cfg.obs_noise_mm * n[1],
        self.object_vel_mm_s,
        float(self.d.qvel[self.ids.wrist_dof]),
      ],
      dtype=np.float32,
    )
    return np.where(np.isfinite(m), m, 0.0).astype(np.float32)

  def substep(self) -> None:
    """One physics step (``sim_dt``). With ``static_friction_ratio_range`` the object's friction
    is first set for it: the static one while it sticks, the sliding one from its breakaway until
    it sticks again (``mdp.stick_or_slip``, from the velocity before the step, as the MJX
    environment does)."""
    if self.cfg.static_friction_ratio_range is not None:
      self.sticking = bool(mdp.stick_or_slip(self.sticking, self.object_vel_mm_s))
      mu = self.friction * (self.static_ratio if self.sticking else 1.0)
      self.m.geom_friction[list(self.ids.object_geoms), 0] = mu
    mujoco.mj_step(self.m, self.d)

  def observation(self) -> np.ndarray:
    w, o, ov, wv = self._meas[0]
    return mdp.observation(w, o, self.goal_mm, ov, wv, self.cfg, np)

  def set_wrist_target(self, target_rad: float) -> None:
    """Sets the wrist target directly (clipped), for callers that drive the wrist themselves
    (the physics tests, a teleoperator). Unlike an action it still moves the wrist after the
    grip, where the MJX environment and ``step`` hold it."""
    lim = self.cfg.wrist_limit_rad
    self.wrist_target = float(np.clip(target_rad, -lim, lim))

  def step(self, action: int | None) -> StepResult:
    """One control step; ``action`` None keeps the wrist target (set_wrist_target callers)."""
    cfg, ids, m, d = self.cfg, self.ids, self.m, self.d
    prev_target, prev_obj_mm = self.wrist_target, self.object_mm
    if not self.gripped and action is not None:
      if int(action) not in (0, 1, 2):
        raise ValueError(f"action must be 0, 1 or 2, got {action!r}")
      self.wrist_target = float(mdp.apply_action(self.wrist_target, int(action), cfg))
    d.ctrl[ids.wrist_act] = self.wrist_target
    d.ctrl[ids.finger_act] = float(mdp.finger_target(self.gripped, self.grip_steps, cfg))
    if cfg.static_friction_ratio_range is None:
      mujoco.mj_step(m, d, nstep=cfg.n_substeps)
    else:  # one substep at a time: the object's friction is the static or the sliding one
      for _ in range(cfg.n_substeps):
        self.substep()
    finite = self.finite
    self._meas = self._meas[1:] + [self._measure()]
    obj_mm = self.object_mm if finite else 0.0
    self.step_count += 1
    out = mdp.outcome(
      np.float64(obj_mm),
      self.goal_mm,
      np.bool_(self.gripped),
      self.grip_steps,
      self.step_count,
      cfg,
      prev_obj_mm=prev_obj_mm,
      prev_wrist_target=prev_target,
      wrist_target=self.wrist_target,
    )
    if out.grip_now:
      self.grip_pos_mm = obj_mm
    self.gripped, self.grip_steps = bool(out.gripped), int(out.grip_steps)
    done = (not finite) or bool(out.terminal) or bool(out.truncated)
    return StepResult(
      obs=self.observation(),
      reward=float(out.reward) if finite else 0.0,
      done=done,
      success=bool(out.success) and finite,
      dropped=bool(out.dropped) and finite,
      truncated=bool(out.truncated) and finite,
      nonfinite=not finite,
      distance_mm=float(out.distance_mm) if finite else 0.0,  # as the MJX environment's
    )
