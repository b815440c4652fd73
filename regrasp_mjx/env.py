"""The sliding re-grasp task on MJX, batched and pure, behind Brax's ``Env`` interface.

Host work happens once in ``__init__`` (load the MJCF, check it, ``put_model``, look up ids);
``reset(key)`` and ``step(state, action)`` are pure and jit-, vmap- and scan-able. Each
environment carries its own friction and mass in its state and builds its model fields from
them inside ``step``, so one batch mixes frictions and masses in one compiled program. Shapes
cannot share a batch: each object has other geom types and collision functions, so MJX compiles
one program per object, reused for every friction and mass.

Control: one control step is ``ctrl_dt / sim_dt`` physics steps (default 5 x 4 ms = 20 ms).
"""

from __future__ import annotations

from regrasp_mjx import mjx_import  # noqa: F401  (first: silences MJX's Warp notice)

# isort: split
import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from flax import struct
from mujoco import mjx

from regrasp_mjx import mdp
from regrasp_mjx.config import EnvConfig


@struct.dataclass
class TaskState:
  """Everything an environment carries between steps (one environment; vmap adds [B])."""

  data: mjx.Data
  goal_mm: jax.Array
  """G_p, []."""
  friction: jax.Array
  """Object-palm friction coefficient, []."""
  mass_g: jax.Array
  """Object mass in g, []."""
  static_ratio: jax.Array | None
  """Static over sliding friction, []; None without ``static_friction_ratio_range`` (MuJoCo's
  one coefficient: the state and the program are those of before the option)."""
  sticking: jax.Array | None
  """The object sticks (static friction) in the next physics step, [] bool; None likewise."""
  wrist_target: jax.Array
  """The wrist servo's target in rad, []."""
  step: jax.Array
  """Control steps taken this episode, [] int32."""
  gripped: jax.Array
  """The grip has been commanded, [] bool."""
  grip_steps: jax.Array
  """Control steps since the grip command, [] int32."""
  grip_pos_mm: jax.Array
  """O_p when the grip was commanded (for overshoot), []."""
  meas: jax.Array
  """Measured [W_p, O_p, O_v, W_v], newest last, [obs_delay_steps + 1, 4]."""
  key: jax.Array
  """PRNG key for observation noise."""


def _metrics_zero() -> dict[str, jax.Array]:
  z = jnp.zeros(())
  return {
    "success": z,
    "dropped": z,
    "truncated": z,
    "nonfinite": z,
    "distance_mm": z,
    "overshoot_mm": z,
    "reward/distance": z,
    "reward/drop": z,
    "reward/shaping": z,
  }


class RegraspEnv(Env):
  """The paper's MDP on MJX: discrete actions {hold, +0.01 rad, -0.01 rad}."""

  def __init__(self, cfg: EnvConfig | None = None):
    self.cfg = cfg = cfg or EnvConfig()
    m = mdp.configured_model(cfg, cfg.ls_iterations)
    self.mj_model = m
    self.ids = mdp.model_ids(m)
    self._base = mdp.base_params(m)
    self._mx = mjx.put_model(m, impl="jax")
    self._data0 = mjx.make_data(self._mx, impl="jax")

  # Brax Env interface -------------------------------------------------------------------------
  @property
  def observation_size(self) -> int:
    return self.cfg.obs_size

  @property
  def action_size(self) -> int:
    """Number of discrete actions (Brax's PPO needs the continuous adapter, brax_adapter.py)."""
    return 3

  @property
  def backend(self) -> str:
    return "mjx"

  @property
  def dt(self) -> float:
    return self.cfg.ctrl_dt

  def reset(self, rng: jax.Array) -> State:
    """A new episode: object at the palm centre (the paper's Stage 1), wrist level, new goal."""
    task = self.reset_task(rng)
    obs = self._observe(task)
    zero = jnp.zeros(())
    info = {"truncation": zero, "goal_mm": task.goal_mm}
    return State(task, obs, zero, zero, _metrics_zero(), info)

  def step(self, state: State, action: jax.Array) -> State:
    """One control step for a discrete action in {0, 1, 2}."""
    task, reward, done, metrics = self.step_task(state.pipeline_state, action)
    obs = self._observe(task)
    info = {**state.info, "truncation": metrics["truncated"], "goal_mm": task.goal_mm}
    return state.replace(
      pipeline_state=task,
      obs=obs,
      reward=reward,
      done=done,
      metrics={**state.metrics, **metrics},
      info=info,
    )

  def step_autoreset(self, state: State, action: jax.Array, key: jax.Array) -> tuple[State, State]:
    """(next state, stepped state): a finished episode restarts from ``reset(key)``.

    The stepped state keeps the finished episode's reward, done, metrics and final observation
    for the learner; the next state is what the following step starts from (its info too: the
    new episode's goal, no truncation).
    """
    stepped = self.step(state, action)
    fresh = self.reset(key)
    done = stepped.done > 0
    reset_or = lambda a, b: jnp.where(done, a, b)  # noqa: E731
    nxt = stepped.replace(
      pipeline_state=jax.tree.map(reset_or, fresh.pipeline_state, stepped.pipeline_state),
      obs=reset_or(fresh.obs, stepped.obs),
      info=jax.tree.map(reset_or, fresh.info, stepped.info),  # reset and step set the same keys
    )
    return nxt, stepped

  # The task itself ----------------------------------------------------------------------------
  def reset_task(
    self,
    rng: jax.Array,
    friction: jax.Array | None = None,
    mass_g: jax.Array | None = None,
    goal_mm: jax.Array | None = None,
  ) -> TaskState:
    """Samples goal, friction and mass (or takes them, for evaluation grids)."""
    cfg = self.cfg
    k_goal, k_mu, k_m, k_noise = jax.random.split(rng, 4)
    u = jax.random.uniform(k_goal, (2,))
    if goal_mm is None:
      goal_mm = mdp.sample_goal(u[0], u[1], cfg, jnp)
    if friction is None:
      lo, hi = cfg.friction_bounds
      friction = jax.random.uniform(k_mu, (), minval=lo, maxval=hi)
    if mass_g is None:
      lo, hi = cfg.mass_bounds_g
      mass_g = jax.random.uniform(k_m, (), minval=lo, maxval=hi)
    static_ratio = sticking = None
    if cfg.static_friction_ratio_range is not None:
      lo, hi = cfg.static_friction_ratio_range
      # Its own key: the other draws stay those of a config without the range.
      u = jax.random.uniform(jax.random.fold_in(rng, 5), ())
      static_ratio = jnp.float32(lo) + (hi - lo) * u
      sticking = jnp.ones((), bool)
    data = self._data0.replace(
      qpos=jnp.asarray(self.mj_model.qpos0, dtype=jnp.float32),
      qvel=jnp.zeros(self.mj_model.nv),
      ctrl=jnp.zeros(self.mj_model.nu),
      qacc_warmstart=jnp.zeros(self.mj_model.nv),
      time=jnp.zeros(()),
    )
    zero = jnp.zeros(())
    task = TaskState(
      data=data,
      goal_mm=jnp.asarray(goal_mm, jnp.float32),
      friction=jnp.asarray(friction, jnp.float32),
      mass_g=jnp.asarray(mass_g, jnp.float32),
      static_ratio=static_ratio,
      sticking=sticking,
      wrist_target=zero,
      step=jnp.zeros((), jnp.int32),
      gripped=jnp.zeros((), bool),
      grip_steps=jnp.zeros((), jnp.int32),
      grip_pos_mm=zero,
      meas=jnp.zeros((cfg.obs_delay_steps + 1, 4)),
      key=k_noise,
    )
    # Fill the delay line with the initial measurement so the first observations are valid.
    m0 = self._measure(task.data, k_noise)
    return task.replace(meas=jnp.broadcast_to(m0, task.meas.shape))

  def model(self, task: TaskState) -> mjx.Model:
    """The MJX model with this environment's friction and mass."""
    p = mdp.randomize(self._base, self.ids, task.friction, task.mass_g, jnp)
    return self._mx.replace(**p._asdict())

  def step_task(self, task: TaskState, action: jax.Array):
    """Advances one control step; returns (task, reward, done, metrics)."""
    cfg, ids = self.cfg, self.ids
    action = jnp.asarray(action, jnp.int32)
    # After the grip command the wrist holds and actions are ignored.
    target = jnp.where(
      task.gripped, task.wrist_target, mdp.apply_action(task.wrist_target, action, cfg, jnp)
    )
    finger = mdp.finger_target(task.gripped, task.grip_steps, cfg, jnp)
    ctrl = task.data.ctrl.at[ids.wrist_act].set(target).at[ids.finger_act].set(finger)
    mx = self.model(task)
    data = task.data.replace(ctrl=ctrl)
    if cfg.fault_nan_rate > 0:  # static: real programs hold no fault-injection ops
      # fold_in(key, 1) would be split(key)[1], the observation noise's key below
      fault = jax.random.uniform(jax.random.fold_in(task.key, 2)) < cfg.fault_nan_rate
      nan = lambda x: jnp.where(fault, jnp.nan, x)  # noqa: E731
      data = data.replace(qpos=nan(data.qpos), qvel=nan(data.qvel))
    sticking = task.sticking
    with jax.named_scope("physics"):  # bench/profile_epoch.py attributes device time by scope
      if cfg.static_friction_ratio_range is None:  # static: one coefficient, no switch
        data = jax.lax.fori_loop(0, cfg.n_substeps, lambda _, d: mjx.step(mx, d), data)
      else:
        data, sticking = jax.lax.fori_loop(
          0, cfg.n_substeps, lambda _, c: self._stick_slip_substep(mx, task, *c), (data, sticking)
        )

    finite = jnp.isfinite(data.qpos).all() & jnp.isfinite(data.qvel).all()
    key, k_noise = jax.random.split(task.key)
    meas_now = self._measure(data, k_noise)
    meas = jnp.concatenate([task.meas[1:], meas_now[None]], axis=0)
    obj_mm = jnp.where(finite, data.qpos[ids.object_y_qpos] * 1000.0, 0.0)
    step = task.step + 1
    out = mdp.outcome(
      obj_mm,
      task.goal_mm,
      task.gripped,
      task.grip_steps,
      step,
      cfg,
      jnp,
      prev_obj_mm=self.object_mm(task),
      prev_wrist_target=task.wrist_target,
      wrist_target=target,
    )
    grip_pos = jnp.where(out.grip_now, obj_mm, task.grip_pos_mm)
    task = task.replace(
      data=data,
      wrist_target=target,
      step=step,
      gripped=out.gripped,
      grip_steps=out.grip_steps,
      grip_pos_mm=grip_pos,
      sticking=sticking,
      meas=jnp.where(finite, meas, 0.0),
      key=key,
    )
    # A non-finite state ends its episode as a failure with a finite (zero) reward.
    reward = jnp.where(finite, out.reward, 0.0)
    done = ~finite | out.terminal | out.truncated

    def f(x):
      return jnp.where(finite, x, False).astype(jnp.float32)

    drop = f(out.dropped)
    metrics = {
      "success": f(out.success),
      "dropped": drop,
      "truncated": f(out.truncated),
      "nonfinite": (~finite).astype(jnp.float32),
      "distance_mm": jnp.where(finite, out.distance_mm, 0.0),
      "overshoot_mm": jnp.where(task.gripped, jnp.abs(obj_mm - grip_pos), 0.0),
      "reward/distance": jnp.where(finite, -(1.0 - drop) * out.distance_mm, 0.0),
      "reward/drop": -cfg.drop_penalty * drop,
      "reward/shaping": jnp.where(finite, out.shaping, 0.0),
    }
    return task, reward, done.astype(jnp.float32), metrics

  def _stick_slip_substep(self, mx: mjx.Model, task: TaskState, data: mjx.Data, sticking):
    """One physics step with the object's friction of this step: the static one while it
    sticks, the sliding one from its breakaway until it sticks again (``mdp.stick_or_slip``,
    from the velocity before the step, as the simulated robot does)."""
    sticking = mdp.stick_or_slip(sticking, data.qvel[self.ids.object_y_dof] * 1000.0, jnp)
    mu = task.friction * jnp.where(sticking, task.static_ratio, 1.0)
    geoms = jnp.array(self.ids.object_geoms)
    mx = mx.replace(geom_friction=mx.geom_friction.at[geoms, 0].set(mu))
    return mjx.step(mx, data), sticking

  def _measure(self, data: mjx.Data, key: jax.Array) -> jax.Array:
    """[W_p, O_p, O_v, W_v] as a sensor would report them, with the configured noise."""
    ids, cfg = self.ids, self.cfg
    n = jax.random.normal(key, (2,))
    w = data.qpos[ids.wrist_qpos] + cfg.obs_noise_rad * n[0]
    o = data.qpos[ids.object_y_qpos] * 1000.0 + cfg.obs_noise_mm * n[1]
    ov = data.qvel[ids.object_y_dof] * 1000.0
    wv = data.qvel[ids.wrist_dof]
    m = jnp.stack([w, o, ov, wv]).astype(jnp.float32)
    return jnp.where(jnp.isfinite(m), m, 0.0)

  def _observe(self, task: TaskState) -> jax.Array:
    """The observation from the oldest entry of the delay line."""
    w, o, ov, wv = task.meas[0]
    return mdp.observation(w, o, task.goal_mm, ov, wv, self.cfg, jnp)

  # Helpers for experts, tests and evaluation --------------------------------------------------
  def object_mm(self, task: TaskState) -> jax.Array:
    """True O_p in mm (no noise or delay)."""
    return task.data.qpos[self.ids.object_y_qpos] * 1000.0

  def object_vel_mm_s(self, task: TaskState) -> jax.Array:
    return task.data.qvel[self.ids.object_y_dof] * 1000.0

  def wrist_rad(self, task: TaskState) -> jax.Array:
    return task.data.qpos[self.ids.wrist_qpos]
