"""Typed, frozen configuration of the environment (the paper's MDP and the options beyond it).

Pure Python (no jax), so the MuJoCo C twin and the deployment code read the same settings.
Trainer configs live beside their trainers; every config is written as JSON next to what it made.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import pathlib
import types
import typing
from typing import Any

from regrasp_mjx import assets


def _check_finite(obj, names: tuple[str, ...], low: float = 0.0, strict: bool = False) -> None:
  """ValueError naming the first of ``names`` that is not a finite number >= low (> if strict);
  a bare ``x < low`` lets NaN through."""
  for name in names:
    v = getattr(obj, name)
    ok = isinstance(v, numbers.Real) and math.isfinite(v) and (v > low if strict else v >= low)
    if not ok:
      raise ValueError(f"{name} must be a finite number {'>' if strict else '>='} {low:g}, got {v}")


def _matches(value: Any, tp: Any) -> bool:
  """Whether a JSON value fits a field's annotation (an int is a float; a list a tuple)."""
  args = typing.get_args(tp)
  if typing.get_origin(tp) in (typing.Union, types.UnionType):
    return any(_matches(value, a) for a in args)
  if tp is type(None):
    return value is None
  if tp is bool:
    return isinstance(value, bool)
  if tp in (int, float):
    kinds = (int,) if tp is int else (int, float)
    return isinstance(value, kinds) and not isinstance(value, bool)
  if tp is str:
    return isinstance(value, str)
  if typing.get_origin(tp) is tuple:
    if not isinstance(value, (list, tuple)):
      return False
    if len(args) == 2 and args[1] is Ellipsis:
      return all(_matches(v, args[0]) for v in value)
    return len(value) == len(args) and all(map(_matches, value, args))
  return True  # another annotation: __post_init__ checks it


def _from_json(cls, d: Any, where: str):
  """``cls(**d)`` for a JSON object ``d``: unknown keys and values of the wrong JSON type are a
  ValueError naming the field (``where``.name), and lists become tuples."""
  if not isinstance(d, dict):
    raise ValueError(f"{where} must be a JSON object, got {type(d).__name__}")
  hints = typing.get_type_hints(cls)
  unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
  if unknown:
    raise ValueError(f"unknown {where} fields: {sorted(unknown)}")
  out = {}
  for k, v in d.items():
    tp = hints[k]
    if dataclasses.is_dataclass(tp):
      continue  # the caller builds nested configs
    if not _matches(v, tp):
      raise ValueError(f"{where}.{k} must be {_type_name(tp)}, got {v!r}")
    out[k] = tuple(v) if isinstance(v, list) else v
  return out


def _type_name(tp: Any) -> str:
  return str(tp).replace("typing.", "").replace("<class '", "").replace("'>", "")


EVAL_SEED_OFFSET = 1_000_003
"""The evaluations' PRNG seed is the run's ``seed`` plus this (the seeds' own are seed + i)."""
MAX_SEED = 2**31
"""Seeds, evaluation's included, stay below this (a PRNG key's int32 range)."""

_INT_FIELDS = {
  "episode_steps": 1,
  "settle_steps": 0,
  "obs_delay_steps": 0,
  "solver_iterations": 1,  # 0 ignores the contacts: 349 m in 0.5 s (bench/experiments/env_limits.py)
  "ls_iterations": 1,
  "c_ls_iterations": 1,
}
"""EnvConfig's integer fields and their least values."""
MAX_SIM_DT = 0.01
"""The longest physics step: half MuJoCo's default contact time constant (solref 0.02 s); at
0.02 s the cuboid held below its friction angle was thrown 170 mm off the palm in 17 control
steps (``bench/experiments/env_limits.py``)."""
MAX_SUBSTEPS = 1000
"""The most physics steps a control step may take (ctrl_dt / sim_dt): a sim_dt typed as 1e-30 is
refused here, not after minutes of compiling (the paper's task takes 5)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class EnvConfig:
  """The sliding re-grasp task. Defaults are the paper's MDP on the training cuboid."""

  object: str = "cuboid"
  """Object asset: cuboid, cylinder, hammer, cuboid_real or cylinder_real."""
  ctrl_dt: float = 0.02
  """Control period in s (the paper does not state it; 50 Hz is a camera-rate loop)."""
  sim_dt: float = 0.004
  """Physics timestep in s; ctrl_dt / sim_dt substeps per control step (5 x 4 ms; 0.002, the
  first release's, passes the same physics tests with twice the physics steps)."""
  palm: str = "pads"
  """Palm contact surface: 'pads' (two sphere pads, the default) or 'box' (the flat palm box,
  box-box contacts: same friction physics; with 2 ms steps, a third of the default's H100
  throughput, BENCHMARKS.md)."""
  episode_steps: int = 150
  """Control steps before an episode is truncated (3 s at 50 Hz; the scripted expert's longest
  episode, always the hammer's, was 95-98 steps in the paper's definition and 120-123 with
  success_after_grip's settle phase: C twin, 100 episodes per object and seed, seeds 0-2, mu
  0.1-0.5, 100-200 g, ``python bench/experiments/expert_episode_lengths.py``)."""
  wrist_step_rad: float = 0.01
  """Wrist-target increment of actions 1 (+) and 2 (-), the paper's 0.01 rad."""
  wrist_limit_rad: float = 0.88
  """The wrist target is clipped to +-wrist_limit_rad (the paper's simulation limit)."""
  goal_min_mm: float = 30.0
  """Goals are drawn uniformly from [-goal_max, -goal_min] U [goal_min, goal_max] mm; goal_min
  is above grip_radius_mm (a goal within it is gripped at the start, 0 mm)."""
  goal_max_mm: float = 50.0
  """See goal_min_mm."""
  grip_radius_mm: float = 10.0
  """The hand grips when |O_p - G_p| <= grip_radius_mm (the paper's done condition)."""
  drop_distance_mm: float = 200.0
  """Gamma (dropped) is set when |O_p - G_p| > drop_distance_mm (the paper's), or when the
  object has slid off the palm: |O_p| > support_mm, where it touches no palm surface and falls
  (the paper's rule alone let an object that fell off and swung back under the palm on its
  slide joints count as gripped at the goal, 271 mm below it)."""
  drop_penalty: float = 10000.0
  """lambda: the reward is -(1 - Gamma)|O_p - G_p| - lambda Gamma, distances in mm."""
  tilt_shaping: float = 0.0
  """k (mm per rad) of a potential-based shaping term added to the reward (Ng, Harada and
  Russell 1999): F = shaping_discount * Phi(s') - Phi(s), Phi = k * W_target * d with d = +1
  when a positive wrist angle slides the object towards the goal and -1 otherwise. It gives the
  ~30 tilt steps before the object first moves, which the paper's reward leaves flat, a
  gradient. 0: the paper's reward; with 2000 PPO learned the task from 3 of 4 seeds within
  131,072 env steps at 512 environments on the CPU; at 4,096 (the gpu preset) seed 0 did not at
  learning rate 3e-4 (H100), and seeds 0-3 did within 1,572,864 env steps at 1e-4, the gpu
  preset's PPO rate (H200) (README, BENCHMARKS.md)."""
  shaping_discount: float = 1.0
  """gamma_s of the shaping term. 1 (the default): F = k (Phi(s') - Phi(s)), which to a learner
  discounting by gamma < 1 is the potential-based term plus a reward of (1 - gamma) k Phi(s') for
  being tilted towards the goal, one that a learned value function cannot cancel. With gamma_s =
  gamma the term is potential-based and PPO still settled on holding (BENCHMARKS.md)."""
  shaping_exact: bool = False
  """True: Phi = 0 after a termination, which keeps the optimal policy of the paper's reward
  exactly but pays the whole potential back on the success step (-k |W_target|: -470 at k = 1000
  for a policy that tilts until the grip at mu 0.3, on the C twin). False: the terminal state
  keeps its potential, an end bonus of k * W_target * d that telescoping leaves in the return."""
  friction_range: tuple[float, float] | None = None
  """Uniform range of the object-palm friction coefficient; None: the object's nominal 0.3. Its
  top, times the static ratio's, is below tan(wrist_limit_rad) (1.21 at 0.88 rad): on the C twin
  the cuboid tilted to the limit slid at 1.2 and moved under 1 mm in 8 s at 1.25; the hammer, whose
  weight sags the wrist to 0.85 rad, did not slide at 1.2 (``bench/experiments/env_limits.py``)."""
  mass_range_g: tuple[float, float] | None = None
  """Uniform range of the object's mass in g (inertia scales with it); None: nominal mass."""
  static_friction_ratio_range: tuple[float, float] | None = None
  """Uniform range of the object's static over sliding friction, each in [1, 3], drawn per
  episode; the friction above is the sliding one. The object sticks with the static friction
  until it moves faster than ``mdp.SLIP_MM_S`` and slides with the sliding one until it slows
  below ``mdp.STICK_MM_S`` (MuJoCo's contact has one coefficient, so it is switched per physics
  step). None: MuJoCo's one coefficient, and no switch in the compiled step."""
  success_after_grip: bool = False
  """False (paper): an episode ends with success when the grip is commanded. True: the fingers
  close, the object settles for settle_steps, and success means it is still within the grip
  radius, which exposes overshoot during the grip."""
  settle_steps: int = 25
  """Control steps simulated after the grip command when success_after_grip (0.5 s)."""
  grip_close_s: float = 0.15
  """Time for the finger target to travel from open to closed once the grip starts."""
  grip_latency_s: float = 0.0
  """Delay between the grip command and the finger starting to close, beyond the one control
  step the command always waits: the finger's target first moves in the control step after
  the one that gripped (ctrl_dt, 20 ms, with 0 here)."""
  obs_noise_mm: float = 0.0
  """Std of Gaussian noise on the observed object position (a camera estimate)."""
  obs_noise_rad: float = 0.0
  """Std of Gaussian noise on the observed wrist angle."""
  obs_delay_steps: int = 0
  """Observations are this many control steps old (camera and link latency)."""
  obs_velocities: bool = False
  """Append object velocity (mm/s) and wrist velocity (rad/s) to the paper's 4 observations."""
  solver_iterations: int = 10
  """Newton solver iterations (MJX)."""
  ls_iterations: int = 10
  """Newton line-search iterations (MJX; the MuJoCo C twin uses c_ls_iterations)."""
  solver_tolerance: float = 1e-8
  """Newton's stopping tolerance on the cost's scaled improvement and gradient (MuJoCo's default;
  0 runs every iteration). MJX computes in float32; BENCHMARKS.md ("The solver's tolerance")
  gives what larger values change in speed and in the trajectories."""
  c_ls_iterations: int = 50
  """Line-search iterations of the MuJoCo C twin, which is unstable below about 30."""
  fault_nan_rate: float = 0.0
  """Testing: per control step, the probability that an environment's physics state is
  overwritten with NaN before stepping (fault injection; 0 in real use). The episode then ends
  as non-finite and counts in train/nonfinite. MJX only; the MuJoCo C twin ignores it."""

  def __post_init__(self):
    assets.check_object(self.object)
    if self.palm not in assets.PALMS:
      raise ValueError(f"unknown palm {self.palm!r}; expected one of {', '.join(assets.PALMS)}")
    _check_finite(self, ("sim_dt", "ctrl_dt"), strict=True)
    ratio = self.ctrl_dt / self.sim_dt
    if not ratio <= MAX_SUBSTEPS:  # inf too, which round() cannot take
      raise ValueError(
        f"ctrl_dt {self.ctrl_dt} / sim_dt {self.sim_dt} = {ratio:g} physics steps a control "
        f"step, more than {MAX_SUBSTEPS}"
      )
    if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6:
      raise ValueError(
        f"ctrl_dt {self.ctrl_dt} must be a positive multiple of sim_dt {self.sim_dt}"
      )
    _check_finite(self, ("wrist_step_rad", "grip_radius_mm", "drop_distance_mm"), strict=True)
    _check_finite(self, ("drop_penalty", "goal_min_mm", "goal_max_mm"))
    for name, low in _INT_FIELDS.items():
      v = getattr(self, name)
      if not isinstance(v, numbers.Integral) or isinstance(v, bool):
        raise ValueError(f"{name} must be an integer, got {v!r}")
      if v < low:
        raise ValueError(f"{name} must be >= {low}, got {v}")
    if not 0 <= self.goal_min_mm <= self.goal_max_mm:
      raise ValueError(
        f"need 0 <= goal_min_mm <= goal_max_mm, got {self.goal_min_mm}, {self.goal_max_mm}"
      )
    if not 0 < self.wrist_limit_rad <= 0.88:
      raise ValueError(f"wrist_limit_rad must be in (0, 0.88], got {self.wrist_limit_rad}")
    if self.goal_min_mm <= self.grip_radius_mm:
      raise ValueError(
        f"goal_min_mm {self.goal_min_mm} must be above grip_radius_mm {self.grip_radius_mm}: a "
        "goal that close is gripped where the object starts (0 mm), with nothing to slide"
      )
    if self.friction_range is not None:
      lo, hi = self.friction_range
      if not 0 < lo <= hi <= 2:
        raise ValueError(f"friction_range must satisfy 0 < lo <= hi <= 2, got {lo}, {hi}")
    if self.mass_range_g is not None:
      lo, hi = self.mass_range_g
      if not 0 < lo <= hi <= 5000:
        raise ValueError(f"mass_range_g must satisfy 0 < lo <= hi <= 5000 g, got {lo}, {hi}")
    if self.static_friction_ratio_range is not None:
      lo, hi = self.static_friction_ratio_range
      if not 1 <= lo <= hi <= 3:
        raise ValueError(
          f"static_friction_ratio_range must satisfy 1 <= lo <= hi <= 3, got {lo}, {hi}"
        )
    static_top = self.friction_bounds[1] * self.static_ratio_bounds[1]
    if static_top >= self.max_static_friction:
      raise ValueError(
        f"the highest static friction, {static_top:g} (friction_range x "
        f"static_friction_ratio_range), must be below tan(wrist_limit_rad "
        f"{self.wrist_limit_rad:g}) = {self.max_static_friction:.3f}: the object cannot "
        "slide on a palm tilted to the wrist's limit, so those episodes cannot succeed"
      )
    if self.sim_dt > MAX_SIM_DT:
      raise ValueError(
        f"sim_dt must be <= {MAX_SIM_DT} s, got {self.sim_dt}: MuJoCo's contacts (time constant "
        "0.02 s) are unstable at longer steps (0.02 s threw the object 17 cm off the palm)"
      )
    if self.success_after_grip and self.settle_steps >= self.episode_steps:
      raise ValueError(
        f"settle_steps {self.settle_steps} must be below episode_steps {self.episode_steps} with "
        "success_after_grip: no episode would last long enough to settle"
      )
    if self.obs_delay_steps > self.episode_steps:  # each environment holds a line this long
      raise ValueError(
        f"obs_delay_steps {self.obs_delay_steps} is longer than an episode ({self.episode_steps})"
      )
    if self.goal_max_mm >= self.drop_distance_mm:
      raise ValueError(
        f"goal_max_mm {self.goal_max_mm} must be below drop_distance_mm {self.drop_distance_mm}: "
        "such a goal counts as dropped from the start"
      )
    if self.goal_max_mm + self.grip_radius_mm >= self.support_mm:
      raise ValueError(
        f"goal_max_mm {self.goal_max_mm} plus grip_radius_mm {self.grip_radius_mm} must be below "
        f"{self.support_mm:g} mm, where the {self.object} leaves the palm ({self.palm}: support_mm)"
      )
    _check_finite(
      self,
      (
        "grip_close_s",
        "grip_latency_s",
        "obs_noise_mm",
        "obs_noise_rad",
        "solver_tolerance",
        "tilt_shaping",
      ),
    )
    if not 0 < self.shaping_discount <= 1:
      raise ValueError(f"shaping_discount must be in (0, 1], got {self.shaping_discount}")
    if not 0 <= self.fault_nan_rate <= 1:
      raise ValueError(f"fault_nan_rate must be in [0, 1], got {self.fault_nan_rate}")

  @property
  def support_mm(self) -> float:
    """|O_p| beyond which the object has left the palm and falls (``assets.support_mm``): 135 mm
    for the training cuboid on the pads."""
    return assets.support_mm(self.object, self.palm)

  @property
  def max_static_friction(self) -> float:
    """tan(wrist_limit_rad): a static friction from here on holds the object on a palm tilted to
    the wrist's limit (training's ranges and eval.py's grids stay below it)."""
    return math.tan(self.wrist_limit_rad)

  @property
  def n_substeps(self) -> int:
    """Physics steps per control step."""
    return int(round(self.ctrl_dt / self.sim_dt))

  @property
  def obs_size(self) -> int:
    """Length of the observation vector."""
    return 6 if self.obs_velocities else 4

  @property
  def obs_names(self) -> tuple[str, ...]:
    """Observation layout with units; the paper's [W_p, O_p, G_p, R_p] first."""
    names = ("wrist_angle_rad", "object_pos_mm", "goal_pos_mm", "distance_mm")
    if self.obs_velocities:
      names += ("object_vel_mm_s", "wrist_vel_rad_s")
    return names

  @property
  def obs_resolution(self) -> tuple[float, ...]:
    """The smallest change of each observation that matters, in obs_names' units: one wrist
    step, 1 mm (a tenth of the grip radius); with obs_velocities 10 mm/s and one wrist step per
    control step. NetConfig.obs_std_floor keeps the normalizer's std at least these."""
    res = (self.wrist_step_rad, 1.0, 1.0, 1.0)
    if self.obs_velocities:
      res += (10.0, self.wrist_step_rad / self.ctrl_dt)
    return res

  @property
  def friction_bounds(self) -> tuple[float, float]:
    """The friction range in force, the nominal value when none is set."""
    mu = assets.OBJECTS[self.object].friction
    return self.friction_range or (mu, mu)

  @property
  def static_ratio_bounds(self) -> tuple[float, float]:
    """The static-over-sliding friction range in force, (1, 1) when none is set."""
    return self.static_friction_ratio_range or (1.0, 1.0)

  @staticmethod
  def fixed_static_ratio(ratio: float) -> tuple[float, float] | None:
    """``static_friction_ratio_range`` for one ratio: None (MuJoCo's one coefficient) at 1."""
    return None if ratio == 1 else (ratio, ratio)

  @property
  def mass_bounds_g(self) -> tuple[float, float]:
    """The mass range in force, the nominal mass when none is set."""
    m = assets.OBJECTS[self.object].mass_g
    return self.mass_range_g or (m, m)

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, d: dict[str, Any]) -> EnvConfig:
    """Inverse of to_dict; unknown keys and mistyped values raise ValueError naming them."""
    return cls(**_from_json(cls, d, "EnvConfig"))


def check_env_flags(object: str, flags) -> None:
  """Checks each command-line flag's EnvConfig fields alone, on ``object``, so that an error
  names the flag that was typed (``--friction 2 1: friction_range must ...``), not the field.
  ``flags``: ``(flag, text, fields)`` triples, ``text`` what was given (None: not given,
  skipped). An unknown object is checked first and named without a flag."""
  EnvConfig(object=object)
  for flag, text, fields in flags:
    if text is None:
      continue
    try:
      EnvConfig(object=object, **fields)
    except ValueError as e:
      raise ValueError(f"{flag} {text}: {e}") from None


POLICY_HEADS = ("categorical", "gaussian")
"""NetConfig.policy_head's choices."""
GAUSSIAN_BIN = 0.5 * math.log(2.0)
"""atanh(1/3): the gaussian head's bin edges, where Brax's tanh(x) crosses +-1/3."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class NetConfig:
  """Network sizes (the paper's Table 2: three-layer MLPs, 128-128 hidden, ReLU)."""

  policy_hidden: tuple[int, ...] = (128, 128)
  """Hidden layers of the policy."""
  policy_head: str = "categorical"
  """How the policy chooses among the three actions while it learns (PPO and GAIL).
  "categorical": three logits, the paper's policy. "gaussian": Brax PPO's head on one axis, a
  mean and a scale per state; a sample x below -GAUSSIAN_BIN is -0.01 rad, above +GAUSSIAN_BIN
  +0.01 rad, between them hold (the bins of tanh(x) at +-1/3), and the entropy bonus is Brax's
  tanh-Gaussian one. Its greedy action, the bin of the mean, is the argmax of the logits
  (GAUSSIAN_BIN, mean, -mean), so evaluation, export and deployment see a categorical policy
  either way (networks.policy_logits). For comparisons with Brax PPO: on this task it learned
  worse than the categorical head in every run measured (BENCHMARKS.md)."""
  value_hidden: tuple[int, ...] = (128, 128)
  """Hidden layers of the value network."""
  disc_hidden: tuple[int, ...] = (128, 128)
  """Hidden layers of the GAIL discriminator on (observation, one-hot action)."""
  obs_clip: float | None = None
  """Normalized observations are clipped to +-obs_clip (0: no clipping). None: the algorithm's
  default, which TrainConfig fills in: 0 for PPO (as Brax's PPO), 10 for GAIL and BC.

  PPO's normalizer starts from its untrained policy's observations, where the object hardly
  moves: its object-position std starts near 4 mm, and a clip of 10 hid every position beyond
  about 40 mm, the goals' range (BENCHMARKS.md, "The observation clip"). GAIL's and
  BC's start from the demonstrations, whose positions span the rail; GAIL's GPU figures were
  measured with the clip of 10."""

  obs_std_floor: bool = False
  """True: the running normalizer's std is kept at least each observation's resolution
  (EnvConfig.obs_resolution: one wrist step, 1 mm), so a quantity that has hardly varied yet
  (the object's position before anything slid: 0.004 mm after PPO's first rollout on the cpu
  preset) is not divided by almost nothing once it moves. False (the default, as Brax's
  normalizer): the std alone, floored at 1e-6. Not a default: on the CPU it did not help PPO
  learn (BENCHMARKS.md, the gaussian head's paragraph)."""

  def __post_init__(self):
    for name in ("policy_hidden", "value_hidden", "disc_hidden"):
      sizes = getattr(self, name)
      if not sizes or any(int(h) < 1 for h in sizes):
        raise ValueError(f"{name} must be a non-empty list of positive sizes, got {sizes}")
    if self.policy_head not in POLICY_HEADS:
      raise ValueError(
        f"unknown policy_head {self.policy_head!r}; expected one of {', '.join(POLICY_HEADS)}"
      )
    if self.obs_clip is not None and not 0 <= self.obs_clip <= 3.4e38:  # float32's, and finite
      raise ValueError(f"obs_clip must be a finite number >= 0, got {self.obs_clip}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class PPOConfig:
  """PPO: clipped surrogate, GAE, value loss, entropy bonus (also GAIL's generator)."""

  learning_rate: float = 3e-4
  """Adam step size of the policy and value networks."""
  discount: float = 0.99
  """gamma. The paper's Table 3 uses 0.95 (the paper preset does too), a 20-step horizon that
  is shorter than the ~30 steps of tilting before the object first moves; 0.99 lets PPO credit
  the tilt with the sliding it causes."""
  gae_lambda: float = 0.95
  """GAE lambda."""
  clip_eps: float = 0.2
  """Surrogate clipping epsilon."""
  entropy_cost: float = 0.003
  """Weight of the entropy bonus."""
  value_cost: float = 0.5
  """Weight of the value loss."""
  num_minibatches: int = 4
  """Minibatches per epoch over a rollout batch."""
  update_epochs: int = 4
  """Passes over each rollout batch."""
  max_grad_norm: float = 0.5
  """Global gradient-norm clip."""
  reward_scale: float = 0.01
  """Scale of the environment reward (mm of distance; -10000 for a drop) before learning."""
  normalize_advantage: bool = True
  """Normalize advantages per minibatch."""

  def __post_init__(self):
    if not 0 < self.discount < 1 or not 0 <= self.gae_lambda <= 1:
      raise ValueError(
        f"need 0 < discount < 1 and 0 <= gae_lambda <= 1, got {self.discount}, {self.gae_lambda}"
      )
    _check_finite(self, ("learning_rate", "clip_eps", "max_grad_norm", "reward_scale"), strict=True)
    _check_finite(self, ("entropy_cost", "value_cost"))
    for name in ("num_minibatches", "update_epochs"):
      if getattr(self, name) < 1:
        raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class GAILConfig:
  """GAIL: a discriminator D(s, a) = P(expert | s, a), its own Adam, inside the jitted update."""

  learning_rate: float = 3e-4
  """Adam step size of the discriminator."""
  disc_updates: int = 2
  """Discriminator steps per PPO update."""
  env_reward_weight: float = 1.0
  """Weight of the (scaled) environment reward mixed into -log(1 - D); it anchors the policy
  to the task once D can no longer tell it from the expert (0: pure GAIL)."""
  grad_penalty: float = 1.0
  """Weight of a zero-centred gradient penalty on expert inputs (0: off)."""
  absorbing: bool = True
  """Treat terminations as entering an absorbing state that the discriminator also judges (DAC),
  removing the survival bias of the positive reward -log(1 - D)."""

  def __post_init__(self):
    _check_finite(self, ("learning_rate",), strict=True)
    _check_finite(self, ("env_reward_weight", "grad_penalty"))
    if self.disc_updates < 1:
      raise ValueError(f"disc_updates must be >= 1, got {self.disc_updates}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class BCConfig:
  """Behaviour cloning: cross-entropy of the policy on the demonstrations (its gradients are
  clipped to ppo.max_grad_norm's global norm, as PPO's are)."""

  learning_rate: float = 1e-3
  """Adam step size."""
  batch_size: int = 64
  """Demonstration pairs per SGD step (sampled with replacement)."""
  steps_per_epoch: int = 200
  """SGD steps per jitted epoch."""

  def __post_init__(self):
    _check_finite(self, ("learning_rate",), strict=True)
    if self.batch_size < 1 or self.steps_per_epoch < 1:
      raise ValueError(
        f"need batch_size >= 1 and steps_per_epoch >= 1, got {self.batch_size}, {self.steps_per_epoch}"
      )


ALGOS = ("gail", "ppo", "bc")


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
  """One training run. Presets: ``TrainConfig.cpu()`` (default), ``.gpu()``, ``.paper()``."""

  algo: str = "gail"
  """gail, ppo or bc."""
  preset: str = "cpu"
  """The preset this config started from (recorded, not used)."""
  env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
  net: NetConfig = dataclasses.field(default_factory=NetConfig)
  ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
  gail: GAILConfig = dataclasses.field(default_factory=GAILConfig)
  bc: BCConfig = dataclasses.field(default_factory=BCConfig)
  num_envs: int = 64
  """Environments stepped in parallel (per seed), sharded over local devices."""
  unroll_length: int = 32
  """Control steps per rollout before each update."""
  updates_per_epoch: int = 8
  """PPO updates in one jitted epoch."""
  epochs: int = 50
  """Upper bound on epochs; training also stops at max_episodes or target_success."""
  max_episodes: int = 0
  """Stop once this many training episodes completed (0: no limit; the paper used 500)."""
  target_success: float = 0.0
  """Stop once evaluation success reaches this (0: never stop early)."""
  eval_envs: int = 100
  """Random-goal trials per evaluation."""
  eval_every: int = 1
  """Evaluate every this many epochs."""
  seed: int = 0
  """Base PRNG seed."""
  seeds: int = 1
  """Seeds trained at once (vmapped in one program)."""
  demos: str = ""
  """Demonstrations file for GAIL and BC ('' = the shipped six cuboid demonstrations)."""
  checkpoint_every_s: float = 30.0
  """Write a checkpoint when this many seconds passed since the last one, and at the end
  (0: after every epoch). The batched environment state makes GPU checkpoints tens of MB."""

  def __post_init__(self):
    if self.algo not in ALGOS:
      raise ValueError(f"unknown algo {self.algo!r}; expected one of {', '.join(ALGOS)}")
    if self.preset not in PRESETS:  # defined below the class, in place when one is made
      raise ValueError(f"unknown preset {self.preset!r}; expected one of {', '.join(PRESETS)}")
    if self.algo == "bc" and self.net.policy_head != "categorical":
      raise ValueError(
        f"net.policy_head {self.net.policy_head!r} is for ppo and gail; bc fits the "
        "categorical policy's logits to the demonstrated actions"
      )
    if self.net.obs_clip is None:  # the algorithm's default (NetConfig.obs_clip)
      clip = 0.0 if self.algo == "ppo" else 10.0
      object.__setattr__(self, "net", dataclasses.replace(self.net, obs_clip=clip))
    for name in (
      "num_envs",
      "unroll_length",
      "updates_per_epoch",
      "epochs",
      "eval_envs",
      "eval_every",
      "seeds",
    ):
      if getattr(self, name) < 1:
        raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
    _check_finite(self, ("checkpoint_every_s",))
    top = MAX_SEED - EVAL_SEED_OFFSET - self.seeds  # seed + i for the seeds, and the evaluation's
    if not 0 <= self.seed < top:
      raise ValueError(f"seed must be in [0, {top}), got {self.seed}")
    if self.max_episodes < 0 or not 0 <= self.target_success <= 1:
      raise ValueError(
        f"need max_episodes >= 0 and 0 <= target_success <= 1, got {self.max_episodes}, {self.target_success}"
      )
    if self.batch_size % self.ppo.num_minibatches:
      raise ValueError(
        f"num_envs x unroll_length = {self.num_envs} x {self.unroll_length} = {self.batch_size}"
        f" is not divisible by ppo.num_minibatches = {self.ppo.num_minibatches}"
      )

  @property
  def batch_size(self) -> int:
    """Transitions per update (per seed)."""
    return self.num_envs * self.unroll_length

  @property
  def env_steps_per_epoch(self) -> int:
    """Environment steps per epoch (per seed); 0 for BC, which does not act while learning."""
    return 0 if self.algo == "bc" else self.batch_size * self.updates_per_epoch

  @classmethod
  def cpu(cls, **kw) -> TrainConfig:
    """Small batches that finish on a 2-core laptop CPU (the default)."""
    base = dict(
      preset="cpu",
      num_envs=64,
      unroll_length=32,
      updates_per_epoch=8,
      epochs=20,
      target_success=0.0,
      eval_envs=100,
    )
    return cls(**{**base, **kw})

  @classmethod
  def gpu(cls, **kw) -> TrainConfig:
    """Thousands of environments, tuned for wall-clock time to success on one GPU.

    PPO's learning rate here is 1e-4, not 3e-4: with minibatches of 16,384 transitions, 1 of 4
    seeds had learned the task within 1,048,576 env steps at 3e-4 and 3 of 4 at 1e-4 (H200;
    BENCHMARKS.md, "PPO's learning rate at large batches"). GAIL keeps 3e-4, at which its
    GPU figures were measured. Pass algo to get the algorithm's preset.
    """
    env = kw.pop("env", EnvConfig(friction_range=(0.1, 0.5), mass_range_g=(100.0, 200.0)))
    lr = 1e-4 if kw.get("algo") == "ppo" else 3e-4
    base = dict(
      preset="gpu",
      env=env,
      num_envs=4096,
      unroll_length=32,
      updates_per_epoch=2,
      epochs=60,
      eval_envs=1000,
      # An evaluation of 1,000 trials costs about as much as 1.7 epochs (150 sequential steps
      # against 64): every second epoch halves that share of the time to success.
      eval_every=2,
      ppo=PPOConfig(num_minibatches=8, update_epochs=2, learning_rate=lr),
    )
    return cls(**{**base, **kw})

  @classmethod
  def paper(cls, **kw) -> TrainConfig:
    """The paper's Table 3: lr 0.001, discount 0.95, minibatch 64, 500 episodes, six demos."""
    base = dict(
      preset="paper",
      num_envs=1,
      unroll_length=64,
      updates_per_epoch=10,
      epochs=1000,
      max_episodes=500,
      eval_envs=50,
      ppo=PPOConfig(learning_rate=1e-3, discount=0.95, num_minibatches=1),
      bc=BCConfig(learning_rate=1e-3, batch_size=64, steps_per_epoch=100),
    )
    return cls(**{**base, **kw})

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)

  @classmethod
  def load(cls, path: str | pathlib.Path) -> TrainConfig:
    """A run's ``config.json``; ValueError naming the file when it is not one (not UTF-8, not
    JSON, unknown or mistyped fields)."""
    path = pathlib.Path(path)
    try:
      return cls.from_dict(json.loads(path.read_text()))
    except UnicodeDecodeError as e:
      raise ValueError(f"{path}: not a valid run config (not UTF-8 text)") from e
    except (ValueError, TypeError, AttributeError) as e:  # JSON and field errors
      raise ValueError(f"{path}: not a valid run config ({e})") from e

  @classmethod
  def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
    """Inverse of to_dict; unknown keys and mistyped values raise ValueError naming them."""
    out = _from_json(cls, d, "TrainConfig")
    subs = {
      "env": EnvConfig,
      "net": NetConfig,
      "ppo": PPOConfig,
      "gail": GAILConfig,
      "bc": BCConfig,
    }
    for k, sub in subs.items():
      if k in d:
        out[k] = sub(**_from_json(sub, d[k], k))
    return cls(**out)


PRESETS = {"cpu": TrainConfig.cpu, "gpu": TrainConfig.gpu, "paper": TrainConfig.paper}
