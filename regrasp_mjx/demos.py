"""Demonstrations: the file format, its validator, and the recorder (``python -m regrasp_mjx.demos``).

Format (schema version 1), one ``.npz`` loaded with ``allow_pickle=False``:

| key | dtype | shape | meaning |
|---|---|---|---|
| ``schema_version`` | int64 | [] | 1 |
| ``obs`` | float32 | [N, obs_dim] | observations, all episodes concatenated |
| ``actions`` | int32 | [N] | discrete actions in {0, 1, 2} taken at ``obs`` |
| ``rewards`` | float32 | [N] | the paper's reward of each step |
| ``episode_lengths`` | int64 | [E] | steps per episode, each >= 1, summing to N |
| ``object`` | unicode | [E] | object asset name per episode |
| ``friction`` | float32 | [E] | object-palm friction per episode |
| ``mass_g`` | float32 | [E] | object mass per episode |
| ``goal_mm`` | float32 | [E] | goal per episode |
| ``success`` | bool | [E] | whether the episode succeeded |
| ``metadata`` | uint8 | [M] | UTF-8 JSON: obs_names (obs_dim strings), env config, source |

Needs numpy and mujoco only (the recorder drives the MuJoCo C twin with the scripted expert).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys

import numpy as np

from regrasp_mjx import __version__, assets, cmdline, io
from regrasp_mjx.config import EnvConfig, check_env_flags

SCHEMA_VERSION = 1
DEFAULT_DEMOS = assets.PROJECT_ROOT / "demos" / "cuboid.npz"


def recorded_path(path) -> str:
  """The demonstrations path a policy's metadata keeps: relative to the project for a file in
  it (``demos/cuboid.npz`` on every checkout), otherwise as given. The SHA-256 beside it is the
  file's identity."""
  try:
    return pathlib.Path(path).resolve().relative_to(assets.PROJECT_ROOT).as_posix()
  except ValueError:
    return str(path)


_PER_STEP = {"obs": np.float32, "actions": np.int32, "rewards": np.float32}
_PER_EPISODE = {
  "episode_lengths": np.int64,
  "friction": np.float32,
  "mass_g": np.float32,
  "goal_mm": np.float32,
  "success": np.bool_,
}


class DemoFileError(io.FileFormatError):
  """A demonstrations file that fails validation; the message names the file and the fault."""


@dataclasses.dataclass(frozen=True)
class Demos:
  """Validated demonstrations, all episodes concatenated along the first axis."""

  obs: np.ndarray
  actions: np.ndarray
  rewards: np.ndarray
  episode_lengths: np.ndarray
  object: np.ndarray
  friction: np.ndarray
  mass_g: np.ndarray
  goal_mm: np.ndarray
  success: np.ndarray
  metadata: dict

  @property
  def n_episodes(self) -> int:
    return int(self.episode_lengths.shape[0])

  @property
  def obs_dim(self) -> int:
    return int(self.obs.shape[1])

  def terminated(self) -> np.ndarray:
    """[E] bool: whether each episode ended in a terminal state (a success, or a failure before
    the recorded environment's ``episode_steps``, i.e. a drop) rather than at the time limit,
    which truncates an episode without ending the task. Without a recorded limit every end
    counts as terminal."""
    env = self.metadata.get("env")
    limit = env.get("episode_steps") if isinstance(env, dict) else None
    if not isinstance(limit, int) or isinstance(limit, bool):
      return np.ones(self.n_episodes, bool)
    return self.success | (self.episode_lengths < limit)

  def to_arrays(self) -> dict[str, np.ndarray]:
    d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "metadata"}
    d["metadata"] = io.json_to_array(self.metadata)
    d["schema_version"] = np.array(SCHEMA_VERSION, np.int64)
    return d


def validate(arrays: dict[str, np.ndarray], name: str = "demonstrations") -> Demos:
  """Checks keys, dtypes, shapes, finiteness, action range and episodes; returns Demos."""

  def fail(msg: str):
    raise DemoFileError(f"{name}: {msg}")

  required = {"schema_version", "metadata", "object", *_PER_STEP, *_PER_EPISODE}
  missing = sorted(required - set(arrays))
  if missing:
    fail(f"missing arrays {missing}")
  unknown = sorted(set(arrays) - required)
  if unknown:
    fail(f"unknown arrays {unknown}")
  v = arrays["schema_version"]
  if v.shape != () or v.dtype.kind not in "iu" or int(v) != SCHEMA_VERSION:
    fail(f"schema_version is {v!r}, expected {SCHEMA_VERSION}")
  for k, dt in {**_PER_STEP, **_PER_EPISODE}.items():
    if arrays[k].dtype != dt:
      fail(f"{k} has dtype {arrays[k].dtype}, expected {np.dtype(dt)}")
  if arrays["object"].dtype.kind != "U":
    fail(f"object has dtype {arrays['object'].dtype}, expected a unicode string array")
  obs = arrays["obs"]
  if obs.ndim != 2 or obs.shape[1] not in (4, 6):
    fail(f"obs has shape {obs.shape}, expected [N, 4] or [N, 6]")
  n = obs.shape[0]
  for k in ("actions", "rewards"):
    if arrays[k].shape != (n,):
      fail(f"{k} has shape {arrays[k].shape}, expected ({n},) to match obs")
  lengths = arrays["episode_lengths"]
  if lengths.ndim != 1 or lengths.shape[0] == 0:
    fail(f"episode_lengths has shape {lengths.shape}, expected [E] with E >= 1")
  e = lengths.shape[0]
  for k in ("object", "friction", "mass_g", "goal_mm", "success"):
    if arrays[k].shape != (e,):
      fail(f"{k} has shape {arrays[k].shape}, expected ({e},), one per episode")
  if (lengths < 1).any():
    fail(f"episode {int(np.argmax(lengths < 1))} is empty (length {int(lengths.min())})")
  if int(lengths.sum()) != n:
    fail(f"episode_lengths sum to {int(lengths.sum())} but obs has {n} steps")
  for k in ("obs", "rewards", "friction", "mass_g", "goal_mm"):
    bad = ~np.isfinite(arrays[k])
    if bad.any():
      fail(f"{k} has {int(bad.sum())} non-finite values")
  acts = arrays["actions"]
  if ((acts < 0) | (acts > 2)).any():
    fail(
      f"actions must be in {{0, 1, 2}}, found {sorted({int(x) for x in acts[(acts < 0) | (acts > 2)]})[:5]}"
    )
  for o in arrays["object"]:
    if str(o) not in assets.OBJECTS:
      fail(f"unknown object {str(o)!r}; expected one of {', '.join(assets.OBJECTS)}")
  if (arrays["friction"] <= 0).any() or (arrays["mass_g"] <= 0).any():
    fail("friction and mass_g must be positive")
  try:
    meta = io.array_to_json(arrays["metadata"], f"{name}: metadata")
  except io.FileFormatError as e:
    raise DemoFileError(str(e)) from e
  if not isinstance(meta, dict) or "obs_names" not in meta:
    fail("metadata must be a JSON object with obs_names")
  names = meta["obs_names"]
  if not isinstance(names, list) or not all(isinstance(s, str) for s in names):
    got = repr(names)
    fail(
      "metadata obs_names must be a list of strings, one per obs column, got "
      + (got if len(got) <= 60 else got[:57] + "...")
    )
  if len(names) != obs.shape[1]:
    fail(f"metadata lists {len(names)} obs_names but obs has {obs.shape[1]} columns")
  return Demos(
    obs=obs,
    actions=acts,
    rewards=arrays["rewards"],
    episode_lengths=lengths,
    object=arrays["object"],
    friction=arrays["friction"],
    mass_g=arrays["mass_g"],
    goal_mm=arrays["goal_mm"],
    success=arrays["success"],
    metadata=meta,
  )


def load(path: str | pathlib.Path) -> Demos:
  """Loads and validates a demonstrations file (no pickle)."""
  try:
    arrays = io.load_npz(path, "demonstrations")
  except io.FileFormatError as e:
    raise DemoFileError(str(e)) from e
  return validate(arrays, f"demonstrations {path}")


# The environment settings that change what a demonstration's states and actions are (the
# physics, the action's size, the grip): randomisation ranges, rewards, noise and the episode's
# length only change which states are seen, or what they earn.
DYNAMICS_FIELDS = (
  "object",
  "palm",
  "sim_dt",
  "ctrl_dt",
  "wrist_step_rad",
  "wrist_limit_rad",
  "grip_close_s",
  "grip_latency_s",
  "settle_steps",
  "solver_iterations",
  "ls_iterations",
  "solver_tolerance",
  "static_friction_ratio_range",
  "obs_delay_steps",  # the expert acted on the state, GAIL's policy on observations this old
)
RECORDED_SINCE = {"static_friction_ratio_range": None}
"""DYNAMICS_FIELDS added after files were shipped, with the value every earlier file had: a file
that does not record one was made before it existed."""


def env_differences(demos: Demos, cfg: EnvConfig) -> list[str]:
  """The ``DYNAMICS_FIELDS`` where the environment the demonstrations record differs from ``cfg``
  (a field the file does not record counts as different), each as ``"name REC (training CUR)"``."""
  recorded = demos.metadata.get("env")
  recorded = recorded if isinstance(recorded, dict) else {}
  current = json.loads(json.dumps(cfg.to_dict()))  # as a file records it: tuples as lists
  out = []
  recorded = {**RECORDED_SINCE, **recorded}
  for k in DYNAMICS_FIELDS:
    if k not in recorded:
      out.append(f"{k} not recorded (training {current[k]!r})")
    elif recorded[k] != current[k]:
      out.append(f"{k} {recorded[k]!r} (training {current[k]!r})")
  return out


def save(path: str | pathlib.Path, demos: Demos) -> pathlib.Path:
  """Validates and writes atomically."""
  arrays = demos.to_arrays()
  validate(arrays, f"demonstrations {path}")
  return io.atomic_save_npz(path, arrays)


def from_episodes(episodes: list[dict], cfg: EnvConfig, source: str) -> Demos:
  """Builds Demos from per-episode dicts of obs [T, D], actions [T], rewards [T] and metadata."""

  def cat(k, dt):
    return np.concatenate([np.asarray(e[k], dt) for e in episodes])

  if not episodes:
    raise ValueError("no episodes to save")
  return Demos(
    obs=cat("obs", np.float32).reshape(-1, cfg.obs_size),
    actions=cat("actions", np.int32),
    rewards=cat("rewards", np.float32),
    episode_lengths=np.array([len(e["actions"]) for e in episodes], np.int64),
    object=np.array([e["object"] for e in episodes], dtype=np.str_),
    friction=np.array([e["friction"] for e in episodes], np.float32),
    mass_g=np.array([e["mass_g"] for e in episodes], np.float32),
    goal_mm=np.array([e["goal_mm"] for e in episodes], np.float32),
    success=np.array([e["success"] for e in episodes], np.bool_),
    metadata={
      "obs_names": list(cfg.obs_names),
      "env": cfg.to_dict(),
      "source": source,
      "version": __version__,
    },
  )


def record_expert(cfg: EnvConfig, episodes: int, seed: int = 0) -> Demos:
  """Runs the scripted expert on the MuJoCo C twin; goal sides alternate, magnitudes random."""
  from regrasp_mjx import expert
  from regrasp_mjx.sim import RegraspSim

  # Independent streams: seeding both generators with ``seed`` made each goal magnitude reuse
  # a uniform that the twin had drawn for an earlier episode's friction or mass.
  sim_seq, goal_seq = np.random.SeedSequence(seed).spawn(2)
  sim = RegraspSim(cfg, seed=int(sim_seq.generate_state(1)[0]))
  rng = np.random.default_rng(goal_seq)
  out = []
  for i in range(episodes):
    mag = rng.uniform(cfg.goal_min_mm, cfg.goal_max_mm)
    obs = sim.reset(goal_mm=mag if i % 2 else -mag)
    ep = {"obs": [], "actions": [], "rewards": []}
    while True:
      a = int(expert.expert_action(sim.object_mm, sim.goal_mm, sim.object_vel_mm_s))
      r = sim.step(a)
      ep["obs"].append(obs)
      ep["actions"].append(a)
      ep["rewards"].append(r.reward)
      obs = r.obs
      if r.done:
        break
    ep.update(
      object=cfg.object,
      friction=sim.friction,
      mass_g=sim.mass_g,
      goal_mm=sim.goal_mm,
      success=r.success,
    )
    out.append(ep)
  return from_episodes(out, cfg, source="scripted expert (regrasp_mjx.expert), MuJoCo C twin")


def main(argv: list[str] | None = None) -> int:
  p = cmdline.Parser(prog="python -m regrasp_mjx.demos", description=__doc__.split("\n")[0])
  sub = p.add_subparsers(dest="cmd", required=True)
  r = sub.add_parser("record", help="record scripted-expert demonstrations")
  r.add_argument("--episodes", type=int, default=6, help="number of episodes (default 6)")
  r.add_argument("--out", type=pathlib.Path, default=DEFAULT_DEMOS, help="output .npz")
  r.add_argument("--object", default="cuboid", help=f"one of {', '.join(assets.OBJECTS)}")
  r.add_argument("--seed", type=int, default=0)
  r.add_argument("--friction", type=float, default=None, help="friction (default nominal)")
  r.add_argument("--mass-g", type=float, default=None, help="mass in g (default nominal)")
  r.add_argument("--obs-velocities", action="store_true", help="record the 6-D observation")
  v = sub.add_parser("validate", help="validate a demonstrations file")
  v.add_argument("file", type=pathlib.Path)
  args = p.parse_args(argv)
  try:
    if args.cmd == "validate":
      d = load(args.file)
      print(
        f"{args.file}: valid, {d.n_episodes} episodes, {d.obs.shape[0]} steps, "
        f"obs_dim {d.obs_dim}, success {d.success.mean():.2f}"
      )
      return 0
    if args.episodes < 1:
      raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    cmdline.check_output(args.out, "--out", "a demonstrations .npz")
    mu, m = args.friction, args.mass_g
    friction, mass = (None if v is None else (v, v) for v in (mu, m))
    check_env_flags(
      args.object,
      (
        ("--friction", mu, {"friction_range": friction}),
        ("--mass-g", m, {"mass_range_g": mass}),
      ),
    )
    cfg = EnvConfig(
      object=args.object,
      friction_range=friction,
      mass_range_g=mass,
      obs_velocities=args.obs_velocities,
    )
    d = record_expert(cfg, args.episodes, args.seed)
    save(args.out, d)
    print(
      f"wrote {args.out}: {d.n_episodes} episodes, {d.obs.shape[0]} steps, "
      f"success {d.success.mean():.2f}"
    )
    return 0
  except (ValueError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2


if __name__ == "__main__":
  sys.exit(main())
