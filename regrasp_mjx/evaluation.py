"""Evaluation sweeps: policies and the scripted expert over objects x friction x mass x trials.

A sweep runs every cell of one object and one static environment setting (grip latency,
observation noise, observation delay, static over sliding friction: static ``EnvConfig`` fields that change the compiled
program) in ONE jitted program, vmapped over (policy, friction, mass, trial); friction, mass,
goal and the noise key are traced inputs, so every grid of the same shape reuses the program.
``Evaluator`` caches the compiled programs per (env config, batch shape, policy parameter
shapes), compiling the programs a sweep lacks concurrently; ``sweep`` returns per-trial
outcomes and per-cell records.

Policies run inside the program as a pure-jnp MLP (ReLU hidden layers, greedy argmax over the
logits) from the numpy policy format (``regrasp_mjx.deploy.policy``); the scripted expert
(which reads the true state) and ``hold`` (always action 0) are policies of the same batch,
selected per policy by a mode flag, so one program serves them all. Policies whose MLPs have
different depths get one program each; widths are zero-padded to the widest, which leaves the
logits unchanged (a zero-weight unit contributes nothing).

Every trial runs with ``success_after_grip`` on internally: after the grip command the fingers
close and the object settles, which measures overshoot. Both success criteria come out of the
same trajectory: the paper's (the grip was commanded within ``grip_radius_mm`` of the goal
before a drop and within ``episode_steps``) and the settled one (still within the radius after
``settle_steps``). Trials are paired: every cell, object and policy sees the same goals and
noise keys, so differences between cells come from friction, mass and policy alone.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import hashlib
import io as _io
import itertools
import json
import math
import os
import pathlib
import re
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from regrasp_mjx import assets, cmdline, expert, io, mdp
from regrasp_mjx.config import EnvConfig
from regrasp_mjx.deploy import policy as np_policy

if TYPE_CHECKING:
  from regrasp_mjx.env import RegraspEnv

TABLE4_OBJECTS = ("cuboid", "cylinder")
EXTRA_OBJECTS = ("hammer", "cuboid_real", "cylinder_real")
DEFAULT_OBJECTS = TABLE4_OBJECTS + EXTRA_OBJECTS
DEFAULT_FRICTION = (0.1, 0.3, 0.5)
# The extra objects use the Table 4 masses too, although the hammer's nominal mass is 255 g and
# the Table 1 objects' are 161 g and 126 g: the grid asks how each shape copes with the same
# mass range, not how it behaves at its own weight.
DEFAULT_MASS_G = (120.0, 150.0, 200.0)
DEFAULT_TRIALS = 50
Z95 = 1.959963984540054
"""The two-sided 95% normal quantile of the Wilson interval."""

# The paper's Table 4: success over 50 random goals, [mass g][mu 0.1, 0.3, 0.5]. The paper's
# PPO and BC rows give the light mass as 100 g where its GAIL rows say 120 g; we keep the
# published masses, so a 120 g cell has a GAIL reference only and a 100 g cell PPO/BC ones.
PAPER_FRICTION = (0.1, 0.3, 0.5)
PAPER_TABLE4: dict[str, dict[str, dict[float, tuple[float, float, float]]]] = {
  "gail": {
    "cuboid": {120.0: (0.88, 0.92, 0.86), 150.0: (0.94, 0.94, 0.96), 200.0: (0.88, 0.84, 0.90)},
    "cylinder": {120.0: (0.82, 0.84, 0.84), 150.0: (0.88, 0.86, 0.86), 200.0: (0.88, 0.84, 0.91)},
  },
  "ppo": {
    "cuboid": {100.0: (0.48, 0.46, 0.44), 150.0: (0.52, 0.56, 0.64), 200.0: (0.53, 0.54, 0.46)},
    "cylinder": {100.0: (0.42, 0.37, 0.46), 150.0: (0.52, 0.54, 0.44), 200.0: (0.42, 0.40, 0.46)},
  },
  "bc": {
    "cuboid": {100.0: (0.66, 0.72, 0.78), 150.0: (0.82, 0.83, 0.81), 200.0: (0.62, 0.78, 0.80)},
    "cylinder": {100.0: (0.78, 0.66, 0.72), 150.0: (0.76, 0.78, 0.76), 200.0: (0.68, 0.64, 0.74)},
  },
}

MODE_MLP, MODE_EXPERT, MODE_HOLD = 0, 1, 2
BUILTIN_POLICIES = ("expert", "hold")


def paper_reference(algo: str, object_name: str, friction: float, mass_g: float) -> float | None:
  """The paper's Table 4 success of ``algo`` in this cell, or None where it published none."""
  rows = PAPER_TABLE4.get(algo, {}).get(object_name, {})
  for m, values in rows.items():
    if abs(m - mass_g) < 1e-6:
      for mu, v in zip(PAPER_FRICTION, values, strict=True):
        if abs(mu - friction) < 1e-9:
          return v
  return None


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
  """The Wilson score interval of a binomial proportion (95% by default), clipped to [0, 1]."""
  if trials < 1 or not 0 <= successes <= trials:
    raise ValueError(f"need 0 <= successes <= trials and trials >= 1, got {successes}/{trials}")
  p = successes / trials
  z2n = z * z / trials
  centre = (p + z2n / 2) / (1 + z2n)
  half = z / (1 + z2n) * math.sqrt(p * (1 - p) / trials + z2n / (4 * trials))
  return max(0.0, centre - half), min(1.0, centre + half)


# ---------------------------------------------------------------------------------------- grid
def _floats(values: Sequence[Any], name: str, unit: str, positive: bool) -> tuple[float, ...]:
  if len(values) == 0:
    raise ValueError(f"empty {name} axis: give at least one value")
  out = []
  for v in values:
    x = float(v)
    if not math.isfinite(x) or (x <= 0 if positive else x < 0):
      bound = "> 0" if positive else ">= 0"
      raise ValueError(f"{name} values must be finite and {bound}{unit}, got {v}")
    out.append(x)
  if len(set(out)) != len(out):
    raise ValueError(f"{name} axis has repeated values: {list(values)}")
  return tuple(out)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Grid:
  """What a sweep covers. Defaults: the paper's Table 4 plus rows for three more objects."""

  objects: tuple[str, ...] = DEFAULT_OBJECTS
  """Object assets, one program each (their geoms differ)."""
  friction: tuple[float, ...] = DEFAULT_FRICTION
  """Object-palm friction coefficients (traced: all share one program)."""
  mass_g: tuple[float, ...] = DEFAULT_MASS_G
  """Object masses in g (traced)."""
  trials: int = DEFAULT_TRIALS
  """Trials per cell; with goals_mm, the goals are cycled to this many."""
  goals_mm: tuple[float, ...] | None = None
  """Explicit goals in mm instead of random ones from the paper's goal set."""
  seed: int = 0
  """Seed of the random goals and of the observation-noise keys."""
  grip_latency_s: tuple[float, ...] = (0.0,)
  """Grip latencies in s (static: one program per value)."""
  obs_noise_mm: tuple[float, ...] = (0.0,)
  """Std of the observed object position's noise in mm (static)."""
  obs_delay_steps: tuple[int, ...] = (0,)
  """Observation delays in control steps (static)."""
  static_friction_ratio: tuple[float, ...] = (1.0,)
  """The object's static over sliding friction, each in [1, 3] (static; the friction axis is the
  sliding one; 1: MuJoCo's one coefficient, EnvConfig.static_friction_ratio_range)."""
  success_after_grip: bool = False
  """Report the settled success (after the grip closed) as "success" instead of the paper's."""

  def __post_init__(self):
    if len(self.objects) == 0:
      raise ValueError("empty objects axis: give at least one object")
    for o in self.objects:
      assets.check_object(o)
    if len(set(self.objects)) != len(self.objects):
      raise ValueError(f"objects axis has repeated values: {list(self.objects)}")
    # Same bounds as EnvConfig's friction_range and mass_range_g (its friction angle, which
    # needs the env's wrist limit, is checked by the sweep).
    fr = _floats(self.friction, "friction", "", positive=True)
    if max(fr) > 2:
      raise ValueError(f"friction values must be <= 2, got {max(fr)}")
    ms = _floats(self.mass_g, "mass", " g", positive=True)
    if max(ms) > 5000:
      raise ValueError(f"mass values must be <= 5000 g, got {max(ms)}")
    if isinstance(self.trials, bool) or int(self.trials) != self.trials or self.trials < 1:
      raise ValueError(f"trials must be an integer >= 1, got {self.trials}")
    if isinstance(self.seed, bool) or int(self.seed) != self.seed or not 0 <= self.seed < 2**32:
      raise ValueError(f"seed must be an integer in [0, 2**32), got {self.seed}")
    if self.goals_mm is not None:
      if len(self.goals_mm) == 0:
        raise ValueError("empty goals axis: give at least one goal or leave --goals out")
      if not all(math.isfinite(float(g)) for g in self.goals_mm):
        raise ValueError(f"goals must be finite mm, got {list(self.goals_mm)}")
    lat = _floats(self.grip_latency_s, "grip latency", " s", positive=False)
    noise = _floats(self.obs_noise_mm, "obs noise", " mm", positive=False)
    if len(self.obs_delay_steps) == 0:
      raise ValueError("empty obs delay axis: give at least one value")
    if any(int(d) != d or d < 0 for d in self.obs_delay_steps):
      raise ValueError(f"obs delay values must be integers >= 0, got {list(self.obs_delay_steps)}")
    if len(set(self.obs_delay_steps)) != len(self.obs_delay_steps):
      raise ValueError(f"obs delay axis has repeated values: {list(self.obs_delay_steps)}")
    ratio = _floats(self.static_friction_ratio, "static friction ratio", "", positive=True)
    if not all(1 <= r <= 3 for r in ratio):
      raise ValueError(f"static friction ratio values must be in [1, 3], got {list(ratio)}")
    object.__setattr__(self, "friction", fr)
    object.__setattr__(self, "mass_g", ms)
    object.__setattr__(self, "static_friction_ratio", ratio)
    object.__setattr__(self, "grip_latency_s", lat)
    object.__setattr__(self, "obs_noise_mm", noise)
    object.__setattr__(self, "obs_delay_steps", tuple(int(d) for d in self.obs_delay_steps))
    if self.goals_mm is not None:
      object.__setattr__(self, "goals_mm", tuple(float(g) for g in self.goals_mm))

  @property
  def criterion(self) -> str:
    return "after_grip" if self.success_after_grip else "paper"

  @property
  def settings(self) -> list[dict[str, Any]]:
    """The static settings (grip latency x obs noise x obs delay x static friction ratio), one
    program per object each; keys ``SETTING_FIELDS``."""
    axes = [getattr(self, k) for k in SETTING_FIELDS]
    return [dict(zip(SETTING_FIELDS, v, strict=True)) for v in itertools.product(*axes)]

  @property
  def cells_per_object(self) -> int:
    return len(self.friction) * len(self.mass_g)

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)


# ------------------------------------------------------------------------------------ policies
@dataclasses.dataclass(frozen=True)
class Policy:
  """A policy as the sweep runs it: numpy MLP layers and normaliser, or a built-in mode."""

  name: str
  mode: int = MODE_MLP
  layers: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
  """[(w [in, out], b [out]), ...]; ReLU after every layer but the last (the logits)."""
  obs_mean: np.ndarray | None = None
  obs_std: np.ndarray | None = None
  obs_clip: float = 0.0
  algo: str = ""
  """gail, ppo or bc (the paper's reference row), expert or hold; '' when unknown."""
  source: str = ""
  ctrl_dt_s: float | None = None
  wrist_step_rad: float | None = None
  obs_names: tuple[str, ...] | None = None
  """What a policy file says it observes, in order (None: not recorded)."""
  actions: tuple[str, ...] | None = None
  """What a policy file says its three logits choose (None: not recorded)."""

  @property
  def obs_dim(self) -> int | None:
    return int(self.layers[0][0].shape[0]) if self.layers else None

  @property
  def depth(self) -> int:
    return len(self.layers)


def expert_policy() -> Policy:
  return Policy(name="expert", mode=MODE_EXPERT, algo="expert", source="regrasp_mjx.expert")


def hold_policy() -> Policy:
  return Policy(name="hold", mode=MODE_HOLD, algo="hold", source="always action 0")


def policy_from_arrays(
  name: str,
  layers: Sequence[tuple[np.ndarray, np.ndarray]],
  obs_mean: np.ndarray,
  obs_std: np.ndarray,
  obs_clip: float,
  algo: str = "",
  source: str = "",
  ctrl_dt_s: float | None = None,
  wrist_step_rad: float | None = None,
  obs_names: Sequence[str] | None = None,
  actions: Sequence[str] | None = None,
) -> Policy:
  """An MLP policy from numpy layers and its observation normaliser."""
  layers = tuple(
    (np.asarray(w, np.float32), np.asarray(b, np.float32).reshape(-1)) for w, b in layers
  )
  if not layers:
    raise ValueError(f"policy {name}: no layers")
  if layers[-1][0].shape[1] != 3:
    raise ValueError(f"policy {name}: {layers[-1][0].shape[1]} logits, expected 3 actions")
  return Policy(
    name=name,
    layers=layers,
    obs_mean=np.asarray(obs_mean, np.float32).reshape(-1),
    obs_std=np.asarray(obs_std, np.float32).reshape(-1),
    obs_clip=float(obs_clip),
    algo=algo,
    source=source,
    ctrl_dt_s=ctrl_dt_s,
    wrist_step_rad=wrist_step_rad,
    obs_names=None if obs_names is None else tuple(obs_names),
    actions=None if actions is None else tuple(actions),
  )


def _policy_file(path: pathlib.Path, name: str) -> Policy:
  # load_policy validates the file; the arrays are then read as stored (float32), not through
  # the runtime's float64 copies.
  meta = np_policy.load_policy(path).metadata
  arrays = io.load_npz(path, "policy")
  n_layers = sum(1 for k in arrays if k.startswith("policy/w"))
  layers = [(arrays[f"policy/w{i}"], arrays[f"policy/b{i}"]) for i in range(n_layers)]
  return policy_from_arrays(
    name,
    layers,
    arrays["obs_mean"],
    arrays["obs_std"],
    float(arrays["obs_clip"]),
    algo=str(meta.get("algo", "")),
    source=str(path),
    ctrl_dt_s=float(meta["ctrl_dt_s"]),
    wrist_step_rad=float(meta["wrist_step_rad"]),
    obs_names=meta["obs_names"],
    actions=meta["actions"],
  )


def _checkpoint(path: pathlib.Path, name: str) -> Policy:
  from regrasp_mjx import export, run

  saved = run.load_run_state(path)
  cfg, ckpt = saved.cfg, saved.path
  host = jax.device_get(saved.state)
  one = jax.tree.map(lambda x: x[0], host)  # seed 0, as the run's own policy.npz
  return policy_from_arrays(
    name,
    export.policy_layers(one.policy_params),
    np.asarray(one.normalizer.mean),
    np.asarray(one.normalizer.std),
    cfg.net.obs_clip,
    algo=cfg.algo,
    source=str(ckpt),
    ctrl_dt_s=cfg.env.ctrl_dt,
    wrist_step_rad=cfg.env.wrist_step_rad,
  )


def _default_name(path: pathlib.Path) -> str:
  if path.is_dir():
    return path.resolve().name
  if re.match(r"^ckpt_\d+$", path.stem) and path.parent.name == "checkpoints":
    return f"{path.resolve().parent.parent.name}@{path.stem}"
  if path.stem.startswith("policy") and (path.parent / "config.json").is_file():
    return path.resolve().parent.name + ("" if path.stem == "policy" else f"@{path.stem}")
  return path.stem


def check_policy_spec(spec: str) -> None:
  """Raises ValueError for a spec that is neither a built-in name nor an existing path."""
  if spec in BUILTIN_POLICIES:
    return
  path = pathlib.Path(spec)
  if not path.exists():
    raise ValueError(
      f"policy {spec}: no such run folder, checkpoint or policy file "
      f"(built-in policies: {', '.join(BUILTIN_POLICIES)})"
    )
  if path.is_dir() and not (path / "config.json").is_file():
    raise ValueError(f"policy {spec}: a folder without config.json is not a run folder")


def load_policy(spec: str, name: str | None = None) -> Policy:
  """A policy from 'expert', 'hold', a run folder, a checkpoint or a numpy policy ``.npz``.

  A run folder's exported ``policy.npz`` is used when present, else its newest checkpoint
  (seed 0). An ``.npz`` holding ``__record__`` is a checkpoint, one holding ``metadata`` a
  policy file.
  """
  if spec == "expert":
    return expert_policy()
  if spec == "hold":
    return hold_policy()
  check_policy_spec(spec)
  path = pathlib.Path(spec)
  name = name or _default_name(path)
  if path.is_dir():
    if (path / "policy.npz").is_file():
      return _policy_file(path / "policy.npz", name)
    return _checkpoint(path, name)
  names = set(io.load_npz(path, "policy"))  # FileFormatError (a ValueError) names the file
  if "__record__" in names:
    return _checkpoint(path, name)
  return _policy_file(path, name)


def load_policies(specs: Sequence[str], include_expert: bool = True) -> list[Policy]:
  """Loads each spec (names made unique); the expert is appended unless already listed."""
  policies = [load_policy(s) for s in specs]
  if include_expert and not any(p.mode == MODE_EXPERT for p in policies):
    policies.append(expert_policy())
  # Unique as file names too (safe_name: "a b" and "a_b" would write one heat map), and "#n"
  # never taken twice ("x.npz x.npz x#2.npz" had named two policies x#2).
  taken: set[str] = set()
  out = []
  for p in policies:
    name, n = p.name, 1
    while safe_name(name) in taken:
      n += 1
      name = f"{p.name}#{n}"
    taken.add(safe_name(name))
    out.append(p if name == p.name else dataclasses.replace(p, name=name))
  return out


def check_policies(policies: Sequence[Policy], cfg: EnvConfig) -> None:
  """Raises ValueError for a policy that the environment cannot drive as it was trained."""
  if not policies:
    raise ValueError("no policies to evaluate")
  for p in policies:
    if p.mode != MODE_MLP:
      continue
    if p.obs_dim != cfg.obs_size:
      raise ValueError(
        f"policy {p.name} ({p.source}) takes {p.obs_dim}-D observations but the environment "
        f"gives {cfg.obs_size}-D {list(cfg.obs_names)}; "
        + (
          "evaluate it with --obs-velocities"
          if p.obs_dim == 6
          else "evaluate it without --obs-velocities"
          if p.obs_dim == 4
          else "it was not trained on this task"
        )
      )
    for field, mine, theirs in (
      ("ctrl_dt", cfg.ctrl_dt, p.ctrl_dt_s),
      ("wrist_step_rad", cfg.wrist_step_rad, p.wrist_step_rad),
    ):
      if theirs is not None and abs(mine - theirs) > 1e-9:
        raise ValueError(
          f"policy {p.name} was trained with {field} {theirs}, the evaluation uses {mine}: "
          "its actions would mean something else"
        )
    # A file's own words for its inputs and outputs (deploy.run reads the same): another order
    # would be fed, or act, otherwise than it learnt.
    if p.obs_names is not None and p.obs_names != cfg.obs_names:
      raise ValueError(
        f"policy {p.name} ({p.source}) observes {list(p.obs_names)}, the environment gives "
        f"{list(cfg.obs_names)}"
      )
    actions = tuple(np_policy.action_labels(cfg.wrist_step_rad))
    if p.actions is not None and p.actions != actions:
      raise ValueError(
        f"policy {p.name} ({p.source}) chooses among {list(p.actions)}, the environment's "
        f"actions are {list(actions)}"
      )


class PolicyBatch(NamedTuple):
  """Stacked parameters of P policies of one depth, widths zero-padded; [P, ...] leaves."""

  mode: jax.Array
  """MODE_MLP, MODE_EXPERT or MODE_HOLD per policy, [P] int32."""
  w: tuple[jax.Array, ...]
  b: tuple[jax.Array, ...]
  obs_mean: jax.Array
  obs_std: jax.Array
  obs_clip: jax.Array


def stack_policies(policies: Sequence[Policy], obs_dim: int) -> PolicyBatch:
  """Stacks policies of one depth (built-in ones get zero weights of that depth)."""
  depths = {p.depth for p in policies if p.mode == MODE_MLP}
  if len(depths) > 1:
    raise ValueError(f"policies of depths {sorted(depths)} cannot share one batch")
  depth = depths.pop() if depths else 2
  hidden = max(
    [w.shape[1] for p in policies if p.mode == MODE_MLP for w, _ in p.layers[:-1]] or [1]
  )
  dims = [obs_dim] + [hidden] * (depth - 1) + [3]
  n = len(policies)
  ws = [np.zeros((n, dims[i], dims[i + 1]), np.float32) for i in range(depth)]
  bs = [np.zeros((n, dims[i + 1]), np.float32) for i in range(depth)]
  mean = np.zeros((n, obs_dim), np.float32)
  std = np.ones((n, obs_dim), np.float32)
  clip = np.zeros((n,), np.float32)
  for i, p in enumerate(policies):
    if p.mode != MODE_MLP:
      continue
    for j, (w, b) in enumerate(p.layers):
      ws[j][i, : w.shape[0], : w.shape[1]] = w
      bs[j][i, : b.shape[0]] = b
    mean[i], std[i], clip[i] = p.obs_mean, p.obs_std, p.obs_clip
  return PolicyBatch(
    mode=np.array([p.mode for p in policies], np.int32),
    w=tuple(ws),
    b=tuple(bs),
    obs_mean=mean,
    obs_std=std,
    obs_clip=clip,
  )


def mlp_action(w, b, obs_mean, obs_std, obs_clip, obs: jax.Array) -> jax.Array:
  """Greedy action of one MLP for observations [..., obs_dim] (the numpy runtime's maths).

  Full float32 products: a GPU's default precision for them (TF32 on an H100) is what the
  exported policy does not compute on the robot's CPU."""
  dot = functools.partial(jnp.matmul, precision=jax.lax.Precision.HIGHEST)
  x = (obs - obs_mean) / obs_std
  x = jnp.where(obs_clip > 0, jnp.clip(x, -obs_clip, obs_clip), x)
  for wi, bi in zip(w[:-1], b[:-1], strict=True):
    x = jax.nn.relu(dot(x, wi) + bi)
  return jnp.argmax(dot(x, w[-1]) + b[-1], axis=-1).astype(jnp.int32)


# ------------------------------------------------------------------------------------- rollout
def finite_errors(obj_mm, goal_mm, gripped, grip_pos_mm, metrics) -> tuple[jax.Array, jax.Array]:
  """(distance to the goal, overshoot past the grip position) a step leaves, in mm: its own
  metrics', or, for a step that went non-finite (whose metrics measure the object at 0 mm), the
  state's before it (``obj_mm``, ``gripped``): the last finite ones are the honest errors."""
  bad = metrics["nonfinite"] > 0
  dist = jnp.where(bad, jnp.abs(obj_mm - goal_mm), metrics["distance_mm"])
  last_over = jnp.where(gripped, jnp.abs(obj_mm - grip_pos_mm), 0.0)
  return dist, jnp.where(bad, last_over, metrics["overshoot_mm"])


class TrialSummary(NamedTuple):
  """Per-trial outcome, [B] each (B = policies x trials, policy-major)."""

  grip_step: jax.Array
  """Control step of the grip command (its count from 1), -1 if none: the paper's success."""
  paper_end_step: jax.Array
  paper_error_mm: jax.Array
  """|O_p - G_p| when the paper's episode ended (grip, drop or timeout)."""
  paper_dropped: jax.Array
  settled_success: jax.Array
  """Still within the grip radius after settling."""
  settled_error_mm: jax.Array
  settled_dropped: jax.Array
  overshoot_mm: jax.Array
  """|O_p(end) - O_p(grip command)| (0 if never gripped)."""
  nonfinite: jax.Array
  end_step: jax.Array


class RolloutOutput(NamedTuple):
  """What one rollout program returns; T = episode_steps + settle_steps."""

  summary: TrialSummary
  object_mm: jax.Array
  """True O_p per control step, [T + 1, B] (index 0: the reset state); constant after a trial's
  end, zero after the loop's last step."""
  wrist_rad: jax.Array
  """W_p per control step, [T + 1, B]."""
  qpos: jax.Array
  """Full qpos of the recorded (video) trials, [T + 1, P, R, nq]."""
  steps: jax.Array
  """Loop iterations run (the last trial's end)."""


def _internal_config(base: EnvConfig, object_name: str, setting: dict[str, Any]) -> EnvConfig:
  """The env the sweep runs: settle after the grip, with settle_steps more room to do it."""
  setting = dict(setting)
  setting["static_friction_ratio_range"] = EnvConfig.fixed_static_ratio(
    setting.pop("static_friction_ratio")
  )
  return dataclasses.replace(
    base,
    object=object_name,
    success_after_grip=True,
    episode_steps=base.episode_steps + base.settle_steps,
    friction_range=None,
    mass_range_g=None,
    **setting,
  )


def make_rollout(env, paper_steps: int) -> Callable[..., RolloutOutput]:
  """The batched rollout of one environment (a RegraspEnv with success_after_grip on).

  ``rollout(policies, friction [K], mass_g [K], goal_mm [K], keys [K, 2], video_k [R])`` runs
  every policy on the same K trials under one ``lax.while_loop`` that stops when all trials
  ended. A trial ends when it settled after the grip, dropped, went non-finite, or reached
  ``paper_steps`` without a grip (the paper's timeout).
  """
  cfg = env.cfg
  horizon = cfg.episode_steps
  nq = env.mj_model.nq

  def rollout(pb: PolicyBatch, friction, mass_g, goal_mm, keys, video_k) -> RolloutOutput:
    n_pol, k = pb.mode.shape[0], friction.shape[0]
    b = n_pol * k
    tasks = jax.vmap(env.reset_task)(keys, friction, mass_g, goal_mm)
    tasks = jax.tree.map(
      lambda x: jnp.broadcast_to(x[None], (n_pol, *x.shape)).reshape((b, *x.shape[1:])), tasks
    )
    mode = jnp.repeat(pb.mode, k)

    def video_q(t):
      return t.data.qpos.reshape(n_pol, k, nq)[:, video_k]

    obj0 = jax.vmap(env.object_mm)(tasks)
    rec_obj = jnp.zeros((horizon + 1, b)).at[0].set(obj0)
    rec_wrist = jnp.zeros((horizon + 1, b)).at[0].set(jax.vmap(env.wrist_rad)(tasks))
    rec_q = jnp.zeros((horizon + 1, n_pol, video_k.shape[0], nq)).at[0].set(video_q(tasks))
    zf, zb, zi = jnp.zeros(b), jnp.zeros(b, bool), jnp.zeros(b, jnp.int32)
    summary = TrialSummary(zi - 1, zi, zf, zb, zb, zf, zb, zf, zb, zi)
    carry = (jnp.int32(0), tasks, ~zb, ~zb, summary, rec_obj, rec_wrist, rec_q)

    def cond(c):
      return (c[0] < horizon) & c[2].any()

    def body(c):
      t, tasks, active, paper_open, s, rec_obj, rec_wrist, rec_q = c
      obs = jax.vmap(env._observe)(tasks)
      obj = jax.vmap(env.object_mm)(tasks)
      vel = jax.vmap(env.object_vel_mm_s)(tasks)
      a_exp = expert.expert_action(obj, tasks.goal_mm, vel, xp=jnp)
      a_mlp = jax.vmap(mlp_action)(
        pb.w, pb.b, pb.obs_mean, pb.obs_std, pb.obs_clip, obs.reshape(n_pol, k, -1)
      ).reshape(b)
      action = jnp.where(mode == MODE_MLP, a_mlp, jnp.where(mode == MODE_EXPERT, a_exp, 0))
      new, _, done, m = jax.vmap(env.step_task)(tasks, action)
      step = new.step
      grip_now = new.gripped & ~tasks.gripped
      dropped = m["dropped"] > 0
      bad = m["nonfinite"] > 0
      dist, over = finite_errors(obj, tasks.goal_mm, tasks.gripped, tasks.grip_pos_mm, m)
      timeout = (step >= paper_steps) & ~new.gripped
      paper_end = paper_open & (grip_now | dropped | bad | timeout)
      end = active & ((done > 0) | timeout)
      w = jnp.where
      s = TrialSummary(
        grip_step=w(active & grip_now, step, s.grip_step),
        paper_end_step=w(paper_end, step, s.paper_end_step),
        paper_error_mm=w(paper_end, dist, s.paper_error_mm),
        paper_dropped=w(paper_end, dropped, s.paper_dropped),
        settled_success=w(end, m["success"] > 0, s.settled_success),
        settled_error_mm=w(end, dist, s.settled_error_mm),
        settled_dropped=w(end, dropped, s.settled_dropped),
        overshoot_mm=w(end, over, s.overshoot_mm),
        nonfinite=w(end, bad, s.nonfinite),
        end_step=w(end, step, s.end_step),
      )

      def keep(old, nw):
        return jnp.where(active.reshape((b,) + (1,) * (nw.ndim - 1)), nw, old)

      tasks = jax.tree.map(keep, tasks, new)
      t = t + 1
      o = jax.vmap(env.object_mm)(tasks)
      rec_obj = rec_obj.at[t].set(jnp.where(jnp.isfinite(o), o, jnp.nan))
      rec_wrist = rec_wrist.at[t].set(jax.vmap(env.wrist_rad)(tasks))
      rec_q = rec_q.at[t].set(video_q(tasks))
      return (t, tasks, active & ~end, paper_open & ~paper_end, s, rec_obj, rec_wrist, rec_q)

    t, _, _, _, s, rec_obj, rec_wrist, rec_q = jax.lax.while_loop(cond, body, carry)
    return RolloutOutput(s, rec_obj, rec_wrist, rec_q, t)

  return rollout


# ------------------------------------------------------------------------ the program store
def program_store(cache: str | pathlib.Path) -> pathlib.Path:
  """eval.py's program store: the folder beside JAX's compilation cache ``cache``."""
  return pathlib.Path(cache) / "regrasp_programs"


@functools.cache
def _register_export_types() -> None:
  """Lets ``jax.export`` serialize the rollout's argument and result trees."""
  from jax import export

  for cls in (PolicyBatch, TrialSummary, RolloutOutput):
    export.register_namedtuple_serialization(cls, serialized_name=f"regrasp_mjx.{cls.__name__}")


@functools.cache
def _code_fingerprint() -> str:
  """A hash of the project's source and assets and of the jax and MuJoCo versions."""
  h = hashlib.sha256()
  pkg = pathlib.Path(__file__).resolve().parent
  for root in (pkg, assets.ASSETS_DIR):
    for f in sorted(root.rglob("*")):
      if f.is_file() and f.suffix in (".py", ".xml", ".stl", ".obj", ".msh", ".png"):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
  for dist, version in cmdline.package_versions(("jax", "jaxlib", "mujoco", "mujoco-mjx")).items():
    h.update(f"{dist}={version or '-'};".encode())
  return h.hexdigest()


def _program_key(cfg: EnvConfig, paper_steps: int, args: tuple) -> str:
  """The program store's file key of one rollout program."""
  leaves, tree = jax.tree.flatten(args)
  shapes = [(np.shape(x), str(np.asarray(x).dtype)) for x in leaves]
  dev = jax.devices()[0]
  # jax settings read while tracing (a matmul's precision, x64, the PRNG's partitioning)
  traced = [
    str(getattr(jax.config, k, None))
    for k in ("jax_default_matmul_precision", "jax_enable_x64", "jax_threefry_partitionable")
  ]
  desc = json.dumps(
    [cfg.to_dict(), paper_steps, str(tree), shapes, dev.platform, dev.device_kind, traced],
    sort_keys=True,
    default=str,
  )
  return hashlib.sha256((_code_fingerprint() + desc).encode()).hexdigest()[:32]


# --------------------------------------------------------------------------------- the sweep
@dataclasses.dataclass
class ObjectRun:
  """Per-trial outcomes of one object under one static setting (host arrays).

  Trials are ordered (friction, mass, trial): trial index k = (i_mu * n_mass + i_m) * N + n.
  """

  object: str
  setting: dict[str, Any]
  policies: list[str]
  friction: np.ndarray
  """[K]"""
  mass_g: np.ndarray
  goal_mm: np.ndarray
  keys: np.ndarray
  """[K, 2] uint32: the reset keys (observation noise)."""
  summary: dict[str, np.ndarray]
  """TrialSummary fields, [P, K] each."""
  object_mm: np.ndarray
  """[T + 1, P, K]"""
  wrist_rad: np.ndarray
  video_k: np.ndarray
  """[R] trial indices whose full qpos was kept."""
  qpos: np.ndarray
  """[T + 1, P, R, nq]"""
  ctrl_dt: float
  loop_steps: int
  """Control steps the program ran (its slowest trial's end): every trial is stepped this often
  (run in chunks, the slowest chunk's: the others stepped fewer)."""


@dataclasses.dataclass
class SweepResult:
  records: list[dict[str, Any]]
  runs: list[ObjectRun]
  grid: Grid
  env: EnvConfig
  policies: list[Policy]
  compile_s: float
  """Time compiling programs not already in this Evaluator (lower + compile, exactly)."""
  run_s: float
  """Wall-clock time running the compiled programs, results on the host."""
  programs: int
  """Distinct programs this sweep ran."""
  compiled: int
  """Of those, how many were compiled by this sweep."""
  loaded: int = 0
  """Of those, how many were read from the Evaluator's program store instead of traced."""


RESULT_FIELDS: dict[str, type] = {
  "policy": str,
  "algo": str,
  "object": str,
  "friction": float,
  "mass_g": float,
  "grip_latency_s": float,
  "obs_noise_mm": float,
  "obs_delay_steps": int,
  "static_friction_ratio": float,
  "criterion": str,
  "trials": int,
  "successes": int,
  "success": float,
  "success_ci_low": float,
  "success_ci_high": float,
  "success_paper": float,
  "success_settled": float,
  "final_error_mm": float,
  "time_to_goal_s": float,
  "drop_rate": float,
  "overshoot_mm": float,
  "nonfinite": int,
  "paper_reference": float,
}
"""One record per policy x cell x static setting, in CSV column order."""
SETTING_FIELDS = ("grip_latency_s", "obs_noise_mm", "obs_delay_steps", "static_friction_ratio")
"""A static setting's keys: SweepGrid's axes of that name, and the records' columns."""
READ_DEFAULTS = {"static_friction_ratio": 1.0}
"""Columns that results files written before them lack, and what those files meant."""
OPTIONAL_FIELDS = ("time_to_goal_s", "overshoot_mm", "paper_reference")
"""Fields that are None where undefined (no success, no grip, no published value)."""


def trial_arrays(grid: Grid, cfg: EnvConfig) -> dict[str, np.ndarray]:
  """The per-trial inputs of one object: friction, mass_g, goal_mm [K] and keys [K, 2]."""
  n = grid.trials
  if grid.goals_mm is not None:
    goals = np.resize(np.asarray(grid.goals_mm, np.float32), n)
  else:
    u = np.random.default_rng(grid.seed).random((n, 2))
    goals = mdp.sample_goal(u[:, 0], u[:, 1], cfg, np).astype(np.float32)
  keys = np.asarray(jax.random.split(jax.random.PRNGKey(grid.seed), n))
  mu, m = np.meshgrid(grid.friction, grid.mass_g, indexing="ij")
  cells = mu.size
  return {
    "friction": np.repeat(mu.reshape(-1), n).astype(np.float32),
    "mass_g": np.repeat(m.reshape(-1), n).astype(np.float32),
    "goal_mm": np.tile(goals, cells),
    "keys": np.tile(keys, (cells, 1)).astype(np.uint32),
  }


def video_trials(grid: Grid, n_videos: int, object_index: int) -> np.ndarray:
  """Trial indices of one object to record for video: video j goes to object j mod n_objects,
  spread evenly over that object's trials (so the videos cover frictions and masses)."""
  r = len(range(object_index, n_videos, len(grid.objects)))
  k = grid.cells_per_object * grid.trials
  r = min(r, k)
  return (
    np.unique(np.linspace(0, k - 1, r).round().astype(np.int32)) if r else np.zeros(0, np.int32)
  )


def _mean(x: np.ndarray) -> float | None:
  return float(np.mean(x)) if x.size else None


def cell_records(run: ObjectRun, grid: Grid, policies: Sequence[Policy]) -> list[dict[str, Any]]:
  """One record per policy and (friction, mass) cell of one ObjectRun."""
  s, n, n_mass = run.summary, grid.trials, len(grid.mass_g)
  after = grid.success_after_grip
  out = []
  for p, pol in enumerate(policies):
    for i_mu, mu in enumerate(grid.friction):
      for i_m, mass in enumerate(grid.mass_g):
        k = slice((i_mu * n_mass + i_m) * n, (i_mu * n_mass + i_m + 1) * n)
        grip = s["grip_step"][p, k]
        paper_ok, settled_ok = grip >= 0, s["settled_success"][p, k]
        ok = settled_ok if after else paper_ok
        wins = int(ok.sum())
        lo, hi = wilson_interval(wins, n)
        err = s["settled_error_mm"][p, k] if after else s["paper_error_mm"][p, k]
        drop = s["settled_dropped"][p, k] if after else s["paper_dropped"][p, k]
        t_goal = _mean(grip[ok] * run.ctrl_dt)
        out.append(
          {
            "policy": pol.name,
            "algo": pol.algo,
            "object": run.object,
            "friction": float(mu),
            "mass_g": float(mass),
            **{k: RESULT_FIELDS[k](run.setting[k]) for k in SETTING_FIELDS},
            "criterion": grid.criterion,
            "trials": n,
            "successes": wins,
            "success": wins / n,
            "success_ci_low": lo,
            "success_ci_high": hi,
            "success_paper": float(paper_ok.mean()),
            "success_settled": float(settled_ok.mean()),
            "final_error_mm": float(err.mean()),
            "time_to_goal_s": t_goal,
            "drop_rate": float(drop.mean()),
            "overshoot_mm": _mean(s["overshoot_mm"][p, k][paper_ok]),
            "nonfinite": int(s["nonfinite"][p, k].sum()),
            "paper_reference": paper_reference(pol.algo, run.object, float(mu), float(mass)),
          }
        )
  return out


def _groups(policies: Sequence[Policy]) -> list[list[int]]:
  """Indices of policies per program: one group per MLP depth, built-ins join the first."""
  by_depth: dict[int, list[int]] = {}
  for i, p in enumerate(policies):
    if p.mode == MODE_MLP:
      by_depth.setdefault(p.depth, []).append(i)
  groups = [by_depth[d] for d in sorted(by_depth)] or [[]]
  groups[0] = sorted(groups[0] + [i for i, p in enumerate(policies) if p.mode != MODE_MLP])
  return groups


class Evaluator:
  """Builds environments and compiles rollout programs once, reused by every sweep.

  A program is cached per (internal env config, policy-batch shapes, number of trials, number
  of recorded video trials), so a second grid of the same shape, other frictions, masses,
  goals, seeds or policy weights included, runs without compiling.
  """

  def __init__(self, program_dir: str | pathlib.Path | None = None, max_batch: int | None = None):
    check_max_batch(max_batch)
    self.max_batch = int(max_batch) if max_batch is not None else default_max_batch()
    """Most trials (policies x trials) one program call steps at once: an object's grid with
    more runs in chunks of at most this many, padded to one shape (one program)."""
    self._envs: dict[EnvConfig, Any] = {}
    self._programs: dict[tuple, Any] = {}
    self.program_dir = pathlib.Path(program_dir) if program_dir is not None else None
    """Where traced programs are kept (``jax.export``), so that a later process skips tracing
    them; None: trace every program (XLA's persistent cache still spares compiling it)."""
    self.loaded = 0
    """Programs taken from program_dir instead of traced, over this Evaluator's life."""

  def env(self, cfg: EnvConfig) -> RegraspEnv:
    """The (cached) MJX environment of cfg."""
    if cfg not in self._envs:
      # The env imports Brax and MJX (seconds), so importing this module stays cheap for the
      # command line's argument checks.
      from regrasp_mjx.env import RegraspEnv

      self._envs[cfg] = RegraspEnv(cfg)
    return self._envs[cfg]

  @staticmethod
  def _key(cfg: EnvConfig, paper_steps: int, args: tuple) -> tuple:
    return (cfg, paper_steps, tuple((x.shape, str(x.dtype)) for x in jax.tree.leaves(args)))

  def compile(self, jobs: Sequence[tuple[EnvConfig, int, tuple]]) -> tuple[int, float]:
    """Compiles the rollouts of (cfg, paper_steps, args) jobs not yet cached; returns how many
    and the seconds taken (lower + compile, measured exactly).

    The programs are lowered in turn and compiled concurrently: XLA compiles outside the GIL,
    and each program holds a full MJX step, so with cores to spare this divides the wait.
    """
    todo = {}
    for cfg, steps, args in jobs:
      key = self._key(cfg, steps, args)
      if key not in self._programs and key not in todo:
        todo[key] = (cfg, steps, args)
    if not todo:
      return 0, 0.0
    for cfg, _, _ in todo.values():
      self.env(cfg)  # host work (MJCF, put_model), not compilation
    t0 = time.perf_counter()
    lowered = [self._lower(cfg, steps, args) for cfg, steps, args in todo.values()]
    workers = max(1, min(len(lowered), os.cpu_count() or 1))
    with ThreadPoolExecutor(workers) as pool:
      compiled = list(pool.map(lambda lo: lo.compile(), lowered))
    self._programs.update(zip(todo, compiled, strict=True))
    return len(todo), time.perf_counter() - t0

  def _lower(self, cfg: EnvConfig, paper_steps: int, args: tuple):
    """The lowered rollout: traced, or rebuilt from program_dir without tracing.

    Tracing a rollout (a full MJX step inside a while loop, vmapped) costs seconds of Python;
    ``jax.export`` keeps the traced StableHLO in program_dir under a key of the program's
    configuration, argument shapes, the project's source and assets, and the versions of jax
    and MuJoCo, so that a change to any of them traces anew. A program that cannot be
    exported or read back is traced as without program_dir.
    """
    if self.program_dir is None:
      return jax.jit(make_rollout(self.env(cfg), paper_steps)).lower(*args)
    from jax import export

    _register_export_types()
    path = self.program_dir / f"rollout_{_program_key(cfg, paper_steps, args)}.jaxexport"
    exp = None
    if path.is_file():
      try:
        exp = export.deserialize(bytearray(path.read_bytes()))
        self.loaded += 1
      except Exception:  # a truncated or foreign file: trace it again
        exp = None
    if exp is None:
      try:
        exp = export.export(jax.jit(make_rollout(self.env(cfg), paper_steps)))(*args)
        io.atomic_write_bytes(path, exp.serialize())
      except (ImportError, ValueError, OSError):  # no flatbuffers, unexportable, read-only dir
        return jax.jit(make_rollout(self.env(cfg), paper_steps)).lower(*args)
    return jax.jit(exp.call).lower(*args)

  def program(self, cfg: EnvConfig, paper_steps: int, args: tuple) -> Any:
    """The compiled rollout for these argument shapes (compiled now if not cached)."""
    self.compile([(cfg, paper_steps, args)])
    return self._programs[self._key(cfg, paper_steps, args)]

  def sweep(
    self,
    policies: Sequence[Policy],
    grid: Grid,
    env: EnvConfig | None = None,
    video: int = 0,
    log: Callable[[str], None] | None = None,
    workers: int = 1,
  ) -> SweepResult:
    """Runs every policy over the grid; ``env`` sets everything the grid does not (episode
    length, settle steps, solver...). ``video`` trials per policy keep their full qpos.

    ``workers``: programs run at once from host threads (1: one after another; more gained
    nothing on an H100, BENCHMARKS.md). ``run_s`` is the wall-clock time of running them all."""
    base = env or EnvConfig()
    check_policies(policies, base)
    if grid.goals_mm is not None and max(abs(g) for g in grid.goals_mm) >= base.drop_distance_mm:
      raise ValueError(
        f"goals must lie within +-{base.drop_distance_mm} mm (the drop distance), "
        f"got {list(grid.goals_mm)}"
      )
    if grid.goals_mm is not None and min(abs(g) for g in grid.goals_mm) <= base.grip_radius_mm:
      raise ValueError(
        f"goals must lie beyond +-{base.grip_radius_mm:g} mm (the grip radius: a goal within it "
        f"is gripped where the object starts, 0 mm), got {list(grid.goals_mm)}"
      )
    static_top = max(grid.friction) * max(grid.static_friction_ratio)
    if static_top >= base.max_static_friction:
      raise ValueError(
        f"friction x static friction ratio must stay below tan(wrist_limit_rad "
        f"{base.wrist_limit_rad:g}) = {base.max_static_friction:.3f}, where the object "
        f"no longer slides at the wrist's limit, got {max(grid.friction):g} x "
        f"{max(grid.static_friction_ratio):g} = {static_top:g}"
      )
    if max(grid.obs_delay_steps) > base.episode_steps:
      raise ValueError(
        f"obs delay values must be at most the episode's {base.episode_steps} steps, got "
        f"{list(grid.obs_delay_steps)}"
      )
    if grid.goals_mm is not None:
      for obj in grid.objects:
        reach = assets.support_mm(obj, base.palm) - base.grip_radius_mm  # the grip window on it
        if max(abs(g) for g in grid.goals_mm) >= reach:
          raise ValueError(
            f"goals must lie within +-{reach:g} mm for the {obj} (where its grip window leaves "
            f"the palm, {base.palm}), got {list(grid.goals_mm)}"
          )
    check_host_memory(grid, len(policies), base.episode_steps + base.settle_steps)
    groups = _groups(policies)
    units = []  # (setting, object, cfg, trial arrays, video trials, [(group, [chunk args])])
    for setting in grid.settings:
      for oi, obj in enumerate(grid.objects):
        cfg = _internal_config(base, obj, setting)
        trials = trial_arrays(grid, cfg)
        vk = video_trials(grid, video, oi)
        jobs = []
        for group in groups:
          pb = stack_policies([policies[i] for i in group], cfg.obs_size)
          size = chunk_size(len(trials["friction"]), len(group), self.max_batch)
          jobs.append((group, [(pb, *c) for c in chunk_trials(trials, vk, size)]))
        units.append((setting, obj, cfg, trials, vk, jobs))
    all_jobs = [
      (u[2], base.episode_steps, args) for u in units for _, chunks in u[5] for args in chunks
    ]
    loaded0 = self.loaded
    n_compiled, compile_s = self.compile(all_jobs)
    if log and n_compiled:
      log(f"compiled {n_compiled} programs in {compile_s:.1f} s")
    flat = [
      (ui, group, args) for ui, u in enumerate(units) for group, chunks in u[5] for args in chunks
    ]

    def execute(job):
      ui, group, args = job
      prog = self.program(units[ui][2], base.episode_steps, args)
      t0 = time.perf_counter()
      out = jax.device_get(jax.block_until_ready(prog(*args)))
      return out, time.perf_counter() - t0

    t0 = time.perf_counter()
    if workers > 1 and len(flat) > 1:
      with ThreadPoolExecutor(min(workers, len(flat))) as pool:
        outs = list(pool.map(execute, flat))
    else:
      outs = [execute(job) for job in flat]
    run_s = time.perf_counter() - t0
    by_unit: dict[int, list] = {}
    done = iter(outs)
    for ui, u in enumerate(units):
      setting, obj, _, trials, vk, jobs = u
      for group, chunks in jobs:
        parts = [next(done) for _ in chunks]
        out = join_chunks([o for o, _ in parts], len(group), len(trials["friction"]), vk)
        by_unit.setdefault(ui, []).append((group, out))
        if log:
          n = len(chunks)
          how = f" in {n} chunks of {chunks[0][1].shape[0]:,}" if n > 1 else ""
          log(
            f"{obj}, {_setting_label(setting)}: {len(group)} policies x "
            f"{len(trials['friction'])} trials{how}, {int(out.steps)} steps in "
            f"{sum(dt for _, dt in parts):.2f} s"
          )
    runs, records = [], []
    for ui, (setting, obj, cfg, trials, vk, _) in enumerate(units):
      parts = by_unit[ui]
      run = _merge(obj, setting, policies, trials, vk, parts, cfg.ctrl_dt)
      runs.append(run)
      records.extend(cell_records(run, grid, policies))
    return SweepResult(
      records=records,
      runs=runs,
      grid=grid,
      env=base,
      policies=list(policies),
      compile_s=compile_s,
      run_s=run_s,
      programs=len({self._key(*j) for j in all_jobs}),
      compiled=n_compiled,
      loaded=self.loaded - loaded0,
    )


def host_bytes(grid: Grid, n_policies: int, steps: int) -> int:
  """What a sweep's results hold in host memory: per policy and trial, the object's and the
  wrist's trajectories ([steps + 1] float32 each) and the summary's ten fields; per trial
  its inputs (friction, mass, goal, key); twice over while the chunks are joined."""
  return 2 * grid_trials(grid) * (n_policies * (8 * (steps + 1) + 40) + 20)


def grid_trials(grid: Grid) -> int:
  """Trials of one policy over the whole grid: settings x objects x cells x trials."""
  return len(grid.settings) * len(grid.objects) * grid.cells_per_object * grid.trials


def check_host_memory(grid: Grid, n_policies: int, steps: int) -> None:
  """Refuses, before anything runs, a grid whose results would not fit in memory (a typo in
  --trials would otherwise end in the kernel's out-of-memory kill, with nothing said)."""
  need, free = host_bytes(grid, n_policies, steps), cmdline.available_memory()
  if free is not None and need > free:
    raise ValueError(
      f"the grid's {grid_trials(grid):,} trials x {n_policies} policies need about {need / 2**30:.1f} GiB "
      f"of host memory for their results, and {free / 2**30:.1f} GiB is free: use fewer "
      "--trials, cells or policies"
    )


def check_max_batch(value: int | None, name: str = "max_batch") -> None:
  """ValueError unless ``value`` is None (the default) or an integer >= 1."""
  if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
    raise ValueError(f"{name} must be an integer >= 1, got {value}")


def default_max_batch() -> int:
  """Trials per program call by default: 262,144 on an accelerator, where the simulation's
  throughput peaks at 65,536-131,072 environments (H100, BENCHMARKS.md); 16,384 on a CPU,
  where 256 environments already step fewer per second than 64 (2-core CPU) and a sweep of
  10,000 policy-trials peaked at 1.3 GB resident (`/usr/bin/time`, 2-core CPU)."""
  return 16_384 if jax.default_backend() == "cpu" else 262_144


def chunk_size(k: int, n_policies: int, max_batch: int) -> int:
  """Trials per chunk: all k when n_policies x k fits in max_batch, else as many as fit (at
  least one), evened out over the chunks so that padding stays under one trial per chunk."""
  cap = max(1, max_batch // n_policies)
  if k <= cap:
    return k
  chunks = -(-k // cap)
  return -(-k // chunks)


def chunk_trials(trials: dict[str, np.ndarray], vk: np.ndarray, size: int) -> list[tuple]:
  """One object's trial arrays cut into chunks of ``size`` trials, the last padded with copies
  of trial 0 (their results are dropped), each with its recorded trials' local indices: one
  length for every chunk, those outside it pointing at trial 0."""
  k = len(trials["friction"])
  if size >= k:
    return [(trials["friction"], trials["mass_g"], trials["goal_mm"], trials["keys"], vk)]
  pad = -k % size
  idx = np.concatenate([np.arange(k), np.zeros(pad, int)])
  out = []
  for start in range(0, k + pad, size):
    part = idx[start : start + size]
    local = np.where((vk >= start) & (vk < start + size), vk - start, 0).astype(np.int32)
    out.append(tuple(trials[f][part] for f in ("friction", "mass_g", "goal_mm", "keys")) + (local,))
  return out


def join_chunks(outs: Sequence[Any], n_policies: int, k: int, vk: np.ndarray) -> RolloutOutput:
  """The chunks' outputs (host arrays) as one rollout over all k trials, padding dropped."""
  if len(outs) == 1:
    return outs[0]
  size = np.asarray(outs[0].summary.grip_step).shape[0] // n_policies

  def per_trial(get, lead):  # [..., P * size] per chunk -> [..., P * k]
    x = np.concatenate([np.asarray(get(o)).reshape(*lead, n_policies, size) for o in outs], -1)
    return x[..., :k].reshape(*lead, n_policies * k)

  t1 = np.asarray(outs[0].object_mm).shape[0]
  qpos = np.array(outs[0].qpos)
  for r, trial in enumerate(np.asarray(vk)):
    qpos[:, :, r] = np.asarray(outs[int(trial) // size].qpos)[:, :, r]
  return RolloutOutput(
    summary=TrialSummary(
      *(per_trial(lambda o, f=f: getattr(o.summary, f), ()) for f in TrialSummary._fields)
    ),
    object_mm=per_trial(lambda o: o.object_mm, (t1,)),
    wrist_rad=per_trial(lambda o: o.wrist_rad, (t1,)),
    qpos=qpos,
    steps=max(int(o.steps) for o in outs),
  )


def _merge(obj, setting, policies, trials, vk, parts, ctrl_dt) -> ObjectRun:
  """Puts the outputs of the per-depth programs back into policy order."""
  order = np.argsort(np.concatenate([np.array(g, int) for g, _ in parts]))
  n_pol, k = len(policies), len(trials["friction"])

  def cat(get, axis):
    return np.concatenate([get(o) for _, o in parts], axis=axis).take(order, axis=axis)

  summary = {
    f: cat(lambda o, f=f: np.asarray(getattr(o.summary, f)).reshape(-1, k), 0)
    for f in TrialSummary._fields
  }
  t1 = parts[0][1].object_mm.shape[0]
  assert summary["grip_step"].shape == (n_pol, k)
  return ObjectRun(
    object=obj,
    setting=dict(setting),
    policies=[p.name for p in policies],
    friction=trials["friction"],
    mass_g=trials["mass_g"],
    goal_mm=trials["goal_mm"],
    keys=trials["keys"],
    summary=summary,
    object_mm=cat(lambda o: np.asarray(o.object_mm).reshape(t1, -1, k), 1),
    wrist_rad=cat(lambda o: np.asarray(o.wrist_rad).reshape(t1, -1, k), 1),
    video_k=np.asarray(vk),
    qpos=cat(lambda o: np.asarray(o.qpos), 1),
    ctrl_dt=ctrl_dt,
    loop_steps=max(int(o.steps) for _, o in parts),
  )


def _setting_label(setting: dict[str, Any]) -> str:
  label = (
    f"grip latency {setting['grip_latency_s']:g} s, obs noise {setting['obs_noise_mm']:g} mm, "
    f"obs delay {setting['obs_delay_steps']} steps"
  )
  r = setting["static_friction_ratio"]
  return label if r == 1 else f"{label}, static friction {r:g} x sliding"


# ------------------------------------------------------------------------------- records I/O
def write_json(
  path: str | pathlib.Path, records: list[dict], meta: dict | None = None
) -> pathlib.Path:
  """Writes {"meta": ..., "records": [...]} atomically (undefined values are null)."""
  return io.atomic_write_json(path, {"meta": meta or {}, "records": records})


def write_csv(path: str | pathlib.Path, records: list[dict]) -> pathlib.Path:
  """Writes one row per record; floats as repr (exact), None as an empty field."""
  buf = _io.StringIO()
  w = csv.DictWriter(buf, fieldnames=list(RESULT_FIELDS), lineterminator="\n")
  w.writeheader()
  for r in records:
    w.writerow(
      {
        k: "" if r[k] is None else repr(r[k]) if isinstance(r[k], float) else r[k]
        for k in RESULT_FIELDS
      }
    )
  return io.atomic_write_bytes(path, buf.getvalue().encode())


def _coerce(field: str, value: Any) -> Any:
  if value is None or (value == "" and field in OPTIONAL_FIELDS):
    if field not in OPTIONAL_FIELDS:
      raise ValueError(f"results field {field!r} is empty")
    return None
  return RESULT_FIELDS[field](value)


def load_results(path: str | pathlib.Path) -> list[dict[str, Any]]:
  """The records of a ``results.json`` or ``results.csv`` (the same records for both)."""
  path = pathlib.Path(path)
  if path.suffix not in (".json", ".csv"):
    raise ValueError(f"{path}: expected a .json or .csv results file")
  try:
    if path.suffix == ".json":
      rows = json.loads(path.read_text())["records"]
    else:
      with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
  except (OSError, ValueError, KeyError, TypeError, csv.Error) as e:  # ValueError: JSON, UTF-8
    raise ValueError(f"{path}: not a readable results file ({type(e).__name__}: {e})") from e
  if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
    raise ValueError(f"{path}: records must be a list of objects")
  out = []
  for i, r in enumerate(rows):
    r = {**READ_DEFAULTS, **r}
    missing = [k for k in RESULT_FIELDS if k not in r]
    if missing:
      raise ValueError(f"{path}: record {i} lacks {', '.join(missing)}")
    try:
      out.append({k: _coerce(k, r[k]) for k in RESULT_FIELDS})
    except (TypeError, ValueError) as e:
      raise ValueError(f"{path}: record {i}: {e}") from e
  return out


# ------------------------------------------------------------------------------------- tables
def _fmt(v: float | None, kind: str) -> str:
  if v is None or (isinstance(v, float) and not math.isfinite(v)):
    return "-"
  if kind == "rate":
    return f"{v:.2f}"
  if kind == "mm":
    return f"{v:.1f}"
  return f"{v:.2f}"


METRICS = {
  "success": ("success rate", "rate"),
  "ci": ("95% Wilson interval of the success rate", "ci"),
  "other": ("success rate under the other criterion", "rate"),
  "final_error_mm": ("mean final error |O_p - G_p| (mm)", "mm"),
  "time_to_goal_s": ("mean time to the grip command over successful trials (s)", "s"),
  "drop_rate": ("drop rate", "rate"),
  "overshoot_mm": ("mean overshoot |O_p(end) - O_p(grip)| over gripped trials (mm)", "mm"),
}


def criterion_text(grid: Grid, env: EnvConfig) -> str:
  if grid.success_after_grip:
    return (
      f"success after the grip: still within {env.grip_radius_mm:g} mm of the goal "
      f"{env.settle_steps} steps after the grip command"
    )
  return (
    f"the paper's success: the grip was commanded within {env.grip_radius_mm:g} mm of the goal "
    f"before a drop and within {env.episode_steps} steps"
  )


def _setting_key(r: dict) -> tuple:
  return tuple(r[k] for k in SETTING_FIELDS)


def format_table(records: list[dict], metric: str = "success") -> str:
  """Records laid out as the paper's Table 4: rows policy x mass, columns object x friction.

  Under each policy with a published Table 4 row, a "paper" row gives the reference where the
  cell (object, friction, mass) matches one; "-" elsewhere. One block per static setting.
  """
  title, kind = METRICS[metric]
  width = 11 if kind == "ci" else 7
  blocks = []
  for st in dict.fromkeys(_setting_key(r) for r in records):
    rs = [r for r in records if _setting_key(r) == st]
    objects = list(dict.fromkeys(r["object"] for r in rs))
    frictions = sorted({r["friction"] for r in rs})
    masses = sorted({r["mass_g"] for r in rs})
    policies = list(dict.fromkeys(r["policy"] for r in rs))
    cell = {(r["policy"], r["object"], r["friction"], r["mass_g"]): r for r in rs}
    label_w = max(14, *(len(p) + 1 for p in policies))

    row = functools.partial(_table_row, label_w=label_w, per_group=len(frictions))
    group_w = width * len(frictions)
    setting = dict(zip(SETTING_FIELDS, st, strict=True))
    lines = [
      f"{title}; {_setting_label(setting)}",
      " " * (label_w + 7) + "".join(" |" + f"  {o}".ljust(group_w) for o in objects),
      row("policy", "mass g", [f"mu {mu:g}".rjust(width) for _ in objects for mu in frictions]),
    ]
    lines.append("-" * len(lines[-1]))
    for p in policies:
      algo = next(r["algo"] for r in rs if r["policy"] == p)
      for mass in masses:
        cells = [
          _cell_text(cell.get((p, o, mu, mass)), metric, kind, width)
          for o in objects
          for mu in frictions
        ]
        lines.append(row(p, f"{mass:g}", cells))
      if metric == "success" and algo in PAPER_TABLE4:
        for mass in masses:
          cells = [
            _fmt(paper_reference(algo, o, mu, mass), "rate").rjust(width)
            for o in objects
            for mu in frictions
          ]
          lines.append(row(f"  paper {algo.upper()}", f"{mass:g}", cells))
    blocks.append("\n".join(lines))
  return "\n\n".join(blocks)


def _table_row(label: str, mass: str, cells: list[str], label_w: int, per_group: int) -> str:
  groups = [cells[i : i + per_group] for i in range(0, len(cells), per_group)]
  return f"{label:<{label_w}}{mass:>7}" + "".join(" |" + "".join(g) for g in groups)


def _cell_text(r: dict | None, metric: str, kind: str, width: int) -> str:
  if r is None:
    return " " * width
  if metric == "ci":
    return f"{r['success_ci_low']:.2f}-{r['success_ci_high']:.2f}".rjust(width)
  if metric == "other":
    v = r["success_paper"] if r["criterion"] == "after_grip" else r["success_settled"]
  else:
    v = r[metric]
  return _fmt(v, kind).rjust(width)


def full_report(result: SweepResult) -> str:
  """Every metric as a Table 4 layout, headed by the criterion and the grid."""
  g, env = result.grid, result.env
  other = "settled" if g.criterion == "paper" else "paper"
  head = [
    f"criterion: {criterion_text(g, env)} (other criterion: {other})",
    f"{g.trials} trials per cell, "
    + (
      f"goals {list(g.goals_mm)} mm"
      if g.goals_mm
      else f"random goals (seed {g.seed}), |goal| in [{env.goal_min_mm:g}, {env.goal_max_mm:g}] mm"
    ),
  ]
  return "\n".join(head) + "\n\n" + "\n\n".join(format_table(result.records, m) for m in METRICS)


# -------------------------------------------------------------------------------------- plots
def safe_name(name: str) -> str:
  """A policy name as a file-name part."""
  return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def _save_figure(fig, path: pathlib.Path) -> pathlib.Path:
  """Writes a PNG atomically (no partial file under the final name)."""
  buf = _io.BytesIO()
  fig.savefig(buf, dpi=100, format="png")
  return io.atomic_write_bytes(path, buf.getvalue())


def plot_heatmaps(result: SweepResult, out_dir: str | pathlib.Path) -> list[pathlib.Path]:
  """One PNG per policy: success over friction x mass, a panel per object (rows: settings).

  One figure is laid out once and redrawn per policy with new values (with the fixed margins,
  this halved the heat maps' time on the CPU).
  """
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  out_dir = pathlib.Path(out_dir)
  g = result.grid
  settings = g.settings
  cell = {
    (
      r["policy"],
      r["object"],
      r["friction"],
      r["mass_g"],
      *_setting_key(r),
    ): r
    for r in result.records
  }

  def values(pol: str, obj: str, st: dict) -> np.ndarray:
    key = _setting_key(st)
    return np.array(
      [[cell[(pol, obj, mu, m, *key)]["success"] for mu in g.friction] for m in g.mass_g]
    )

  w_in = max(5.5, 2.8 * len(g.objects) + 1.2)
  h_in = 2.4 * len(settings) + 0.8
  fig, axes = plt.subplots(len(settings), len(g.objects), figsize=(w_in, h_in), squeeze=False)
  panels = []  # (image, texts [mass][mu], object, setting)
  zero = np.zeros((len(g.mass_g), len(g.friction)))
  for si, st in enumerate(settings):
    for oi, obj in enumerate(g.objects):
      ax = axes[si, oi]
      im = ax.imshow(zero, vmin=0, vmax=1, cmap="RdYlGn", origin="lower", aspect="auto")
      texts = [
        [ax.text(j, i, "", ha="center", va="center", fontsize=8) for j in range(len(g.friction))]
        for i in range(len(g.mass_g))
      ]
      ax.set_xticks(range(len(g.friction)), [f"{x:g}" for x in g.friction])
      ax.set_yticks(range(len(g.mass_g)), [f"{x:g}" for x in g.mass_g])
      ax.set_xlabel("friction")
      if oi == 0:
        ax.set_ylabel("mass g")
      title = obj if len(settings) == 1 else f"{obj}\n{_setting_label(st)}"
      ax.set_title(title, fontsize=8 if len(settings) > 1 else 10)
      panels.append((im, texts, obj, st))
  # Fixed margins in inches (a layout engine re-measured every text on every save).
  top_in = 0.75 if len(settings) == 1 else 0.95
  fig.subplots_adjust(
    left=0.75 / w_in,
    right=1 - 1.25 / w_in,
    bottom=0.55 / h_in,
    top=1 - top_in / h_in,
    wspace=0.35,
    hspace=0.75 if len(settings) > 1 else 0.3,
  )
  cax = fig.add_axes((1 - 1.0 / w_in, 0.55 / h_in, 0.15 / w_in, 1 - (0.55 + top_in) / h_in))
  fig.colorbar(panels[0][0], cax=cax, label=f"success ({g.criterion})")
  suptitle = fig.suptitle("", fontsize=10)
  paths = []
  for pol in result.policies:
    for im, texts, obj, st in panels:
      a = values(pol.name, obj, st)
      im.set_data(a)
      for (i, j), v in np.ndenumerate(a):
        texts[i][j].set_text(f"{v:.2f}")
    suptitle.set_text(f"{pol.name}: success over friction x mass, {g.trials} trials per cell")
    paths.append(_save_figure(fig, out_dir / f"heatmap_{safe_name(pol.name)}.png"))
  plt.close(fig)
  return paths


def example_trials(grid: Grid, n: int = 3) -> list[int]:
  """Trial indices for trajectory plots: trial i at friction i (cycled), the middle mass."""
  n_mass, out = len(grid.mass_g), []
  for i in range(min(n, grid.trials * len(grid.friction))):
    i_mu = i % len(grid.friction)
    trial = (i // len(grid.friction) + i) % grid.trials
    out.append((i_mu * n_mass + n_mass // 2) * grid.trials + trial)
  return out


def plot_trajectories(
  result: SweepResult, out_dir: str | pathlib.Path, n: int = 3
) -> list[pathlib.Path]:
  """The paper's Fig. 6 d-f per policy: O_p, G_p and W_p against time for a few trials, a row
  per object (first static setting).

  Trials are paired across policies (same goals), so one figure is laid out once and redrawn
  per policy with that policy's curves, instead of building 30 axes per policy.
  """
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  out_dir = pathlib.Path(out_dir)
  runs = [r for r in result.runs if r.setting == result.grid.settings[0]]
  ks = example_trials(result.grid, n)
  after = result.grid.success_after_grip
  w_in, h_in = 4.2 * len(ks), 2.6 * len(runs)
  fig, axes = plt.subplots(len(runs), len(ks), figsize=(w_in, h_in), squeeze=False)
  panels = []  # (run, k, axes, twin axes, object line, grip line, wrist line, title)
  for ri, run in enumerate(runs):
    for ci, k in enumerate(ks):
      ax = axes[ri, ci]
      (obj_line,) = ax.plot([], [], label="object O_p")
      ax.axhline(run.goal_mm[k], color="k", ls="--", lw=1, label="goal G_p")
      grip_line = ax.axvline(0.0, color="g", ls=":", lw=1, label="grip command")
      ax.set_ylabel("mm")
      ax2 = ax.twinx()
      (wrist_line,) = ax2.plot([], [], color="tab:red", lw=1, label="wrist W_p")
      ax2.set_ylabel("rad", color="tab:red")
      title = ax.set_title("", fontsize=9)
      if ri == len(runs) - 1:
        ax.set_xlabel("time s")
      if ri == 0 and ci == 0:
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="best")
      panels.append((run, k, ax, ax2, obj_line, grip_line, wrist_line, title))
  suptitle = fig.suptitle("")
  # Fixed margins in inches: tight_layout measured every text of the twin axes and took
  # longer than drawing the figure.
  fig.subplots_adjust(
    left=0.75 / w_in,
    right=1 - 0.75 / w_in,
    bottom=0.55 / h_in,
    top=1 - 0.65 / h_in,
    wspace=0.55,
    hspace=0.6,
  )
  paths = []
  for p, pol in enumerate(result.policies):
    for run, k, ax, ax2, obj_line, grip_line, wrist_line, title in panels:
      end = int(run.summary["end_step"][p, k])
      t = np.arange(end + 1) * run.ctrl_dt
      obj_line.set_data(t, run.object_mm[: end + 1, p, k])
      wrist_line.set_data(t, run.wrist_rad[: end + 1, p, k])
      grip = int(run.summary["grip_step"][p, k])
      grip_line.set_xdata([grip * run.ctrl_dt] * 2)
      grip_line.set_visible(grip >= 0)
      for a in (ax, ax2):
        a.relim(visible_only=True)
        a.autoscale_view()
      won = run.summary["settled_success"][p, k] if after else grip >= 0
      ok = "success" if won else "fail"
      title.set_text(f"{run.object}, mu {run.friction[k]:g}, {run.mass_g[k]:g} g: {ok}")
    suptitle.set_text(f"{pol.name}: object position, goal and wrist angle")
    paths.append(_save_figure(fig, out_dir / f"trajectories_{safe_name(pol.name)}.png"))
  plt.close(fig)
  return paths


def write_outputs(
  result: SweepResult, out_dir: str | pathlib.Path, plots: bool = True
) -> dict[str, Any]:
  """table.txt, results.json, results.csv and (with ``plots``) the PNGs; returns the paths."""
  out_dir = pathlib.Path(out_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  report = full_report(result)
  meta = {
    "grid": result.grid.to_dict(),
    "env": result.env.to_dict(),
    "policies": [{"name": p.name, "algo": p.algo, "source": p.source} for p in result.policies],
    "criterion": criterion_text(result.grid, result.env),
    "compile_s": result.compile_s,
    "run_s": result.run_s,
    "programs": result.programs,
    "device": jax.devices()[0].device_kind,
  }
  paths: dict[str, Any] = {
    "json": write_json(out_dir / "results.json", result.records, meta),
    "csv": write_csv(out_dir / "results.csv", result.records),
    "table": io.atomic_write_bytes(out_dir / "table.txt", (report + "\n").encode()),
  }
  written = []
  if plots:
    paths["heatmaps"] = plot_heatmaps(result, out_dir)
    paths["trajectories"] = plot_trajectories(result, out_dir)
    written = [*paths["heatmaps"], *paths["trajectories"]]
  # An earlier sweep's plots in the folder (other policies, or this one --no-plots) would sit
  # beside results they do not show.
  for old in [*out_dir.glob("heatmap_*.png"), *out_dir.glob("trajectories_*.png")]:
    if old not in written:
      old.unlink(missing_ok=True)
  return paths
