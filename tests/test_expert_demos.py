"""The scripted expert's success rate, and the demonstrations format and its validator."""

import dataclasses
import hashlib
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from regrasp_mjx import assets, demos, expert, io
from regrasp_mjx.config import EnvConfig
from regrasp_mjx.deploy.policy import load_policy
from regrasp_mjx.sim import RegraspSim

RANDOMIZED = dict(friction_range=(0.1, 0.5), mass_range_g=(100.0, 200.0))


def _c_success(cfg, episodes, act=None, seed=0):
  """Success rate on the C twin of ``act(obs)`` (a policy's), or of the scripted expert."""
  sim = RegraspSim(cfg, seed=seed)
  wins = 0
  for _ in range(episodes):
    obs = sim.reset()
    while True:
      if act is None:
        a = int(expert.expert_action(sim.object_mm, sim.goal_mm, sim.object_vel_mm_s))
      else:
        a = act(obs)
      r = sim.step(a)
      obs = r.obs
      if r.done:
        break
    wins += r.success
  return wins / episodes


@pytest.mark.parametrize("settle", [False, True])
def test_expert_success_on_the_c_twin(settle):
  cfg = EnvConfig(success_after_grip=settle, **RANDOMIZED)
  assert _c_success(cfg, 100) >= 0.98


def test_expert_success_in_mjx_batch(cuboid_env):
  env = cuboid_env
  n, horizon = 32, 110

  def rollout(key):
    k1, k2, k3 = jax.random.split(key, 3)
    task = env.reset_task(
      k1,
      friction=jax.random.uniform(k2, (), minval=0.1, maxval=0.5),
      mass_g=jax.random.uniform(k3, (), minval=100.0, maxval=200.0),
    )

    def body(carry, _):
      t, done, win = carry
      a = expert.expert_action(env.object_mm(t), t.goal_mm, env.object_vel_mm_s(t), xp=jnp)
      t2, _, d, m = env.step_task(t, a)
      win = jnp.where(done, win, m["success"])
      t2 = jax.tree.map(lambda x, y: jnp.where(done, x, y), t, t2)
      return (t2, done | (d > 0), win), None

    (_, _, win), _ = jax.lax.scan(body, (task, jnp.array(False), jnp.array(0.0)), None, horizon)
    return win

  wins = jax.jit(jax.vmap(rollout))(jax.random.split(jax.random.PRNGKey(7), n))
  assert float(wins.mean()) >= 0.98


@pytest.mark.parametrize("name, velocities", [("cuboid.npz", False), ("cuboid_vel.npz", True)])
def test_shipped_demos_are_what_the_documented_command_records(name, velocities):
  """README: ``python -m regrasp_mjx.demos record --episodes 6 [--obs-velocities] --out
  demos/NAME``, run in the environment training uses by default (until 2026-12-18 the 4-D file
  was an older physics')."""
  cfg = EnvConfig(obs_velocities=velocities)
  d = demos.load(assets.PROJECT_ROOT / "demos" / name)
  assert d.n_episodes == 6 and d.success.all() and d.obs_dim == cfg.obs_size
  assert (d.goal_mm > 0).any() and (d.goal_mm < 0).any()
  # Every field the file records matches; one added since (static_friction_ratio_range) takes
  # its default, which is the environment the file was recorded in.
  assert EnvConfig.from_dict(d.metadata["env"]) == cfg
  assert demos.env_differences(d, cfg) == []
  again = demos.record_expert(cfg, episodes=6, seed=0)
  np.testing.assert_array_equal(again.episode_lengths, d.episode_lengths)
  np.testing.assert_array_equal(again.actions, d.actions)
  np.testing.assert_allclose(again.obs, d.obs, atol=1e-3)


def test_shipped_policies_learned_from_the_shipped_demonstrations():
  """Re-recording a shipped demonstrations file leaves every GAIL and BC policy learned from it,
  and the figures of them, to a file that is no longer there: each policy names the file and its
  SHA-256, and takes that file's observation. (The four trained before 2026-12-19 evening name
  it by the absolute path of the checkout that trained them; policies since, by its path in
  the project: ``demos.recorded_path``.)"""
  shipped = sorted((assets.PROJECT_ROOT / "policies").glob("*.npz"))
  metas = {p.name: load_policy(p).metadata for p in shipped}
  learned = {name: m for name, m in metas.items() if m["algo"] in ("gail", "bc")}
  assert len(learned) == 5, shipped
  files = {p.name: p for p in (assets.PROJECT_ROOT / "demos").glob("*.npz")}
  digest = {name: hashlib.sha256(p.read_bytes()).hexdigest() for name, p in files.items()}
  obs_dim = {name: demos.load(p).obs_dim for name, p in files.items()}
  used = set()
  for name, meta in learned.items():
    record = meta["demos"]
    source = pathlib.PurePath(record["path"]).name
    assert source in files, (name, record)
    assert record["sha256"] == digest[source], name
    assert len(meta["obs_names"]) == obs_dim[source], name
    used.add(source)
  assert used == {"cuboid.npz", "cuboid_vel.npz"}


def test_shipped_settled_policy_holds_the_object_after_the_grip():
  """``policies/gail_settled.npz`` (6-D observation, trained on the settled criterion) keeps the
  object in the grip window once the finger has closed, where the paper-criterion GAIL overshoots;
  on the MuJoCo C twin, friction 0.1-0.5 and 100-200 g (README: 0.42-1.00 per cell of the eval
  grid against 0.00-0.20)."""
  settled = load_policy(assets.PROJECT_ROOT / "policies" / "gail_settled.npz")
  paper = load_policy(assets.PROJECT_ROOT / "policies" / "gail_cuboid.npz")
  meta = settled.metadata["config"]["env"]
  assert meta["obs_velocities"] and meta["success_after_grip"]
  cfg = dict(success_after_grip=True, **RANDOMIZED)
  ours = _c_success(EnvConfig(obs_velocities=True, **cfg), 40, settled.act)
  theirs = _c_success(EnvConfig(**cfg), 40, paper.act)
  assert ours >= 0.8 and theirs <= 0.3, (ours, theirs)


def test_recorded_demonstrations_path_is_the_same_on_every_checkout(tmp_path):
  assert demos.recorded_path(demos.DEFAULT_DEMOS) == "demos/cuboid.npz"
  assert demos.recorded_path(str(demos.DEFAULT_DEMOS)) == "demos/cuboid.npz"
  outside = tmp_path / "mine.npz"
  assert demos.recorded_path(outside) == str(outside)


def test_only_terminal_demonstration_ends_count_as_absorbing():
  """A demonstration held to the time limit was truncated, not ended: GAIL's expert side gets
  no absorbing transition for it (the policy's side counts only terminations too)."""
  cfg = EnvConfig()
  sim = RegraspSim(cfg, seed=0)
  obs = sim.reset(goal_mm=40.0)
  ep = {"obs": [], "actions": [], "rewards": []}
  while True:  # holding level: the object never slides, the episode runs out
    r = sim.step(0)
    ep["obs"].append(obs)
    ep["actions"].append(0)
    ep["rewards"].append(r.reward)
    obs = r.obs
    if r.done:
      break
  ep.update(object="cuboid", friction=sim.friction, mass_g=sim.mass_g, goal_mm=40.0, success=False)
  assert len(ep["actions"]) == cfg.episode_steps and not r.success
  shipped = demos.load(demos.DEFAULT_DEMOS)
  mixed = demos.from_episodes([ep], cfg, "test")
  np.testing.assert_array_equal(mixed.terminated(), [False])
  np.testing.assert_array_equal(shipped.terminated(), np.ones(6, bool))
  # A failure before the limit (a drop) is terminal; without a recorded limit every end is.
  short = dataclasses.replace(mixed, episode_lengths=np.array([cfg.episode_steps - 1]))
  np.testing.assert_array_equal(short.terminated(), [True])
  for meta in ({}, {"env": "cuboid"}, {"env": {"episode_steps": "150"}}):
    unknown = dataclasses.replace(mixed, metadata={"obs_names": list(cfg.obs_names), **meta})
    np.testing.assert_array_equal(unknown.terminated(), [True])


def test_env_differences_name_each_dynamics_field():
  d = demos.load(demos.DEFAULT_DEMOS)
  env = dict(d.metadata["env"], sim_dt=0.002)
  del env["palm"]
  old = dataclasses.replace(d, metadata={**d.metadata, "env": env})
  assert demos.env_differences(old, EnvConfig(object="cylinder")) == [
    "object 'cuboid' (training 'cylinder')",
    "palm not recorded (training 'pads')",
    "sim_dt 0.002 (training 0.004)",
  ]
  # Ranges, rewards and the episode's length do not change what a demonstrated step is.
  cfg = EnvConfig(friction_range=(0.1, 0.5), tilt_shaping=2000.0, episode_steps=100)
  assert demos.env_differences(d, cfg) == []


def test_recorded_goals_do_not_reuse_the_twins_uniforms():
  """The goal stream is independent of the twin's: with one seed for both, goal i was drawn from
  the twin's i-th uniform, which for i = 6 and 7 had set episode 0's friction and mass."""
  cfg = EnvConfig(**RANDOMIZED)
  d = demos.record_expert(cfg, episodes=8, seed=0)
  u_goal = (np.abs(d.goal_mm) - cfg.goal_min_mm) / (cfg.goal_max_mm - cfg.goal_min_mm)
  u_fric = (d.friction - 0.1) / 0.4
  u_mass = (d.mass_g - 100.0) / 100.0
  gaps = np.abs(u_goal[:, None] - np.concatenate([u_fric, u_mass])[None, :])
  assert gaps.min() > 1e-5, np.unravel_index(gaps.argmin(), gaps.shape)


def _good(tmp_path):
  d = demos.record_expert(EnvConfig(), episodes=2, seed=3)
  return d.to_arrays()


def _corrupt(arrays, **changes):
  a = dict(arrays)
  for k, v in changes.items():
    if v is None:
      a.pop(k)
    else:
      a[k] = v
  return a


@pytest.mark.parametrize(
  "mutate, msg",
  [
    (lambda a: _corrupt(a, actions=None), r"missing arrays \['actions'\]"),
    (lambda a: _corrupt(a, extra=np.zeros(3)), r"unknown arrays \['extra'\]"),
    (lambda a: _corrupt(a, actions=a["actions"].astype(np.float32)), "actions has dtype float32"),
    (lambda a: _corrupt(a, obs=a["obs"][:, :3]), r"obs has shape \(\d+, 3\)"),
    (lambda a: _corrupt(a, rewards=a["rewards"][:-1]), "rewards has shape"),
    (
      lambda a: _corrupt(
        a,
        obs=np.where(
          np.arange(a["obs"].size).reshape(a["obs"].shape) == 5, np.nan, a["obs"]
        ).astype(np.float32),
      ),
      "obs has 1 non-finite values",
    ),
    (
      lambda a: _corrupt(
        a, actions=np.where(np.arange(a["actions"].size) == 0, 7, a["actions"]).astype(np.int32)
      ),
      r"actions must be in \{0, 1, 2\}, found \[7\]",
    ),
    (
      lambda a: _corrupt(a, episode_lengths=np.array([0, a["obs"].shape[0]], np.int64)),
      "episode 0 is empty",
    ),
    (lambda a: _corrupt(a, episode_lengths=np.array([1, 1], np.int64)), "episode_lengths sum to 2"),
    (lambda a: _corrupt(a, schema_version=np.array(9, np.int64)), "schema_version"),
    (lambda a: _corrupt(a, object=np.array(["anvil", "cuboid"])), "unknown object 'anvil'"),
    (
      lambda a: _corrupt(a, metadata=np.frombuffer(b"{not json", np.uint8).copy()),
      "not valid JSON",
    ),
  ],
)
def test_validator_rejects_each_fault(tmp_path, mutate, msg):
  arrays = mutate(_good(tmp_path))
  path = tmp_path / "bad.npz"
  np.savez(path, **arrays)
  with pytest.raises(demos.DemoFileError, match=msg) as e:
    demos.load(path)
  assert str(path) in str(e.value)


@pytest.mark.parametrize(
  "obs_names, msg",
  [
    (None, "obs_names must be a list of strings, one per obs column, got None"),
    (5, "obs_names must be a list of strings, one per obs column, got 5"),
    ("abcd", "obs_names must be a list of strings, one per obs column, got 'abcd'"),
    (["a", "b", 3, "d"], r"obs_names must be a list of strings, .*got \['a', 'b', 3, 'd'\]"),
    (["a", "b", "c"], "metadata lists 3 obs_names but obs has 4 columns"),
  ],
  ids=["null", "number", "string", "non_string_item", "wrong_length"],
)
def test_validator_checks_obs_names(tmp_path, obs_names, msg):
  a = _good(tmp_path)
  meta = {**io.array_to_json(a["metadata"]), "obs_names": obs_names}
  path = io.atomic_save_npz(tmp_path / "bad.npz", {**a, "metadata": io.json_to_array(meta)})
  with pytest.raises(demos.DemoFileError, match=msg) as e:
    demos.load(path)
  assert str(e.value).startswith(f"demonstrations {path}: metadata") and "\n" not in str(e.value)
  if obs_names is None:  # the command line: one line, exit 2, no traceback
    r = subprocess.run(
      [sys.executable, "-m", "regrasp_mjx.demos", "validate", str(path)],
      capture_output=True,
      text=True,
    )
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [f"error: {e.value}"], r.stderr


def test_validator_rejects_files_that_are_not_demos(tmp_path):
  (tmp_path / "empty.npz").write_bytes(b"")
  with pytest.raises(demos.DemoFileError, match="file is empty"):
    demos.load(tmp_path / "empty.npz")
  (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04garbage")
  with pytest.raises(demos.DemoFileError, match="not a readable .npz"):
    demos.load(tmp_path / "junk.npz")
  with pytest.raises(demos.DemoFileError, match="is a directory"):
    demos.load(tmp_path)
  np.savez(tmp_path / "obj.npz", obs=np.array([{"a": 1}], dtype=object))
  with pytest.raises(demos.DemoFileError, match="without pickle"):
    demos.load(tmp_path / "obj.npz")


def test_record_and_validate_cli(tmp_path):
  out = tmp_path / "d.npz"
  cmd = [sys.executable, "-m", "regrasp_mjx.demos"]
  r = subprocess.run(
    cmd + ["record", "--episodes", "2", "--out", str(out)], capture_output=True, text=True
  )
  assert r.returncode == 0, r.stderr
  assert demos.load(out).n_episodes == 2
  r = subprocess.run(cmd + ["validate", str(out)], capture_output=True, text=True)
  assert r.returncode == 0 and "valid, 2 episodes" in r.stdout
  r = subprocess.run(
    cmd + ["record", "--episodes", "0", "--out", str(out)], capture_output=True, text=True
  )
  assert r.returncode == 2 and r.stderr.strip() == "error: --episodes must be >= 1, got 0"
  r = subprocess.run(cmd + ["validate", str(tmp_path / "none.npz")], capture_output=True, text=True)
  assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr


def test_atomic_save_leaves_no_partial_file(tmp_path):
  path = tmp_path / "x.npz"
  with pytest.raises(TypeError):
    io.atomic_save_npz(path, {"a": np.array([object()], dtype=object)})
  assert not path.exists() and not list(tmp_path.iterdir())
