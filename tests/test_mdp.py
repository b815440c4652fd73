"""The paper's MDP on hand-built values: reward, termination, observation, actions, goals."""

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest

from regrasp_mjx import mdp
from regrasp_mjx.config import EnvConfig

CFG = EnvConfig()


def _out(obj, goal, gripped=False, grip_steps=0, step=1, cfg=CFG):
  return mdp.outcome(np.float64(obj), goal, np.bool_(gripped), grip_steps, step, cfg)


def test_reward_distance_and_drop():
  # 35 mm from the goal, not dropped: reward = -(1 - 0) * 35 - 10000 * 0 = -35.
  o = _out(5.0, 40.0)
  assert o.reward == pytest.approx(-35.0) and not o.dropped and not o.terminal
  # 210 mm away: dropped, reward = -(1 - 1) * 210 - 10000 * 1 = -10000, terminal.
  o = _out(-170.0, 40.0)
  assert o.dropped and o.reward == pytest.approx(-10000.0) and o.terminal and not o.success
  # Exactly 200 mm is not dropped (Gamma needs > 200 mm): on the 320 mm cuboid_real, which
  # stays on the pads to |O_p| = 205 mm (the 180 mm cuboid leaves them at 135 mm).
  real = dataclasses.replace(CFG, object="cuboid_real")
  assert not _out(-160.0, 40.0, cfg=real).dropped and _out(-160.1, 40.0, cfg=real).dropped


def test_an_object_off_the_palm_is_dropped():
  # The cuboid (180 mm) leaves the pads (+-45 mm) at |O_p| > 135 mm, well within the paper's
  # 200 mm of a goal; past it, it is dropped (and a palm box, 60 mm, holds it 15 mm longer).
  assert CFG.support_mm == 135.0
  assert dataclasses.replace(CFG, palm="box").support_mm == 150.0
  o = _out(-136.0, -30.0)  # 106 mm from the goal
  assert o.dropped and o.terminal and o.reward == pytest.approx(-10000.0) and not o.success
  assert not _out(-134.0, -30.0).dropped and not _out(134.0, 30.0).dropped
  assert _out(136.0, 30.0).dropped
  got = mdp.outcome(jnp.float32(-136.0), -30.0, jnp.bool_(False), 0, 1, CFG, jnp)
  assert bool(got.dropped)


def test_grip_window_ends_paper_episode_with_success():
  o = _out(31.0, 40.0)  # 9 mm <= 10 mm: grip
  assert o.grip_now and o.gripped and o.success and o.terminal
  o = _out(29.9, 40.0)  # 10.1 mm: no grip
  assert not o.grip_now and not o.terminal


def test_settle_mode_judges_after_the_grip():
  cfg = dataclasses.replace(CFG, success_after_grip=True, settle_steps=3)
  o = _out(31.0, 40.0, cfg=cfg)
  assert o.grip_now and not o.terminal and not o.success
  o = _out(45.0, 40.0, gripped=True, grip_steps=2, cfg=cfg)  # 3rd step after the grip, 5 mm
  assert o.terminal and o.success and o.grip_steps == 3
  o = _out(52.0, 40.0, gripped=True, grip_steps=2, cfg=cfg)  # overshot to 12 mm: failure
  assert o.terminal and not o.success


def _shaped_episode(cfg, wrists, objs, goal=40.0):
  """Per-step (paper reward, shaped reward, terminal) along a hand-made trajectory."""
  rows = []
  for t in range(1, len(wrists)):
    kw = dict(prev_obj_mm=objs[t - 1], prev_wrist_target=wrists[t - 1], wrist_target=wrists[t])
    paper = _out(objs[t], goal, step=t)
    shaped = mdp.outcome(np.float64(objs[t]), goal, np.bool_(False), 0, t, cfg, **kw)
    rows.append((float(paper.reward), float(shaped.reward), bool(shaped.terminal)))
  return rows


def test_tilt_shaping_is_potential_based():
  cfg = dataclasses.replace(CFG, tilt_shaping=1000.0, shaping_discount=0.9, shaping_exact=True)
  # Goal at +40 mm: a negative wrist angle slides the object towards +y, i.e. towards it.
  rows = _shaped_episode(cfg, [0.0, -0.01], [0.0, 0.0])
  assert rows[0][1] - rows[0][0] == pytest.approx(0.9 * 1000.0 * 0.01)
  rows = _shaped_episode(cfg, [0.0, 0.01], [0.0, 0.0])
  assert rows[0][1] - rows[0][0] == pytest.approx(-0.9 * 1000.0 * 0.01)
  # Tilt 35 steps towards the goal, slide into the grip window: the discounted shaping terms
  # telescope to -Phi(s_0) = 0 because the terminal state's potential is 0.
  wrists = [-0.01 * min(t, 35) for t in range(51)]
  objs = [0.0] * 36 + [2.0 * t for t in range(1, 16)]
  rows = _shaped_episode(cfg, wrists, objs)
  assert rows[-1][2] and not any(r[2] for r in rows[:-1]), "one termination, at the end"
  total = sum(0.9**t * (shaped - paper) for t, (paper, shaped, _) in enumerate(rows))
  assert abs(sum(s - p for p, s, _ in rows[:-1])) > 10.0, "the shaping must act on the way"
  assert total == pytest.approx(0.0, abs=1e-6)
  # Not exact (the default): the terminal state keeps its potential, 0.35 rad towards the goal.
  rows = _shaped_episode(dataclasses.replace(cfg, shaping_exact=False), wrists, objs)
  total = sum(0.9**t * (shaped - paper) for t, (paper, shaped, _) in enumerate(rows))
  assert total == pytest.approx(0.9**50 * 1000.0 * 0.35, rel=1e-6)
  # Off (the default): the paper's reward whatever the wrist does.
  rows = _shaped_episode(CFG, [0.0, -0.3], [0.0, 1.0])
  assert rows[0][0] == rows[0][1]


def test_truncation_at_episode_end():
  o = _out(0.0, 40.0, step=CFG.episode_steps)
  assert o.truncated and not o.terminal
  assert not _out(0.0, 40.0, step=CFG.episode_steps - 1).truncated


def test_actions_step_and_clip():
  assert mdp.apply_action(0.0, 1, CFG) == pytest.approx(0.01)
  assert mdp.apply_action(0.0, 2, CFG) == pytest.approx(-0.01)
  assert mdp.apply_action(0.3, 0, CFG) == pytest.approx(0.3)
  assert mdp.apply_action(0.875, 1, CFG) == pytest.approx(0.88)
  assert mdp.apply_action(-0.88, 2, CFG) == pytest.approx(-0.88)
  # Same arithmetic in jax.
  assert float(mdp.apply_action(jnp.float32(0.875), jnp.int32(1), CFG, jnp)) == pytest.approx(0.88)


def test_observation_layout():
  obs = mdp.observation(0.2, -12.0, 40.0, 5.0, 0.1, CFG)
  np.testing.assert_allclose(obs, [0.2, -12.0, 40.0, 52.0], rtol=1e-6)
  cfg = dataclasses.replace(CFG, obs_velocities=True)
  obs = mdp.observation(0.2, -12.0, 40.0, 5.0, 0.1, cfg)
  np.testing.assert_allclose(obs, [0.2, -12.0, 40.0, 52.0, 5.0, 0.1], rtol=1e-6)
  assert len(cfg.obs_names) == 6


def test_goals_cover_both_sides_of_the_paper_set():
  rng = np.random.default_rng(0)
  g = mdp.sample_goal(rng.uniform(size=10000), rng.uniform(size=10000), CFG)
  assert ((np.abs(g) >= 30) & (np.abs(g) <= 50)).all()
  assert 0.45 < (g > 0).mean() < 0.55


def test_finger_ramp():
  cfg = dataclasses.replace(CFG, grip_close_s=0.1, grip_latency_s=0.04)
  assert mdp.finger_target(False, 10, cfg) == mdp.FINGER_OPEN
  assert mdp.finger_target(True, 2, cfg) == pytest.approx(mdp.FINGER_OPEN)  # still in latency
  half = mdp.FINGER_OPEN + 0.5 * (mdp.FINGER_CLOSED - mdp.FINGER_OPEN)
  assert mdp.finger_target(True, 4.5, cfg) == pytest.approx(half)  # 0.09 s - 0.04 s = half of 0.1
  assert mdp.finger_target(True, 20, cfg) == pytest.approx(mdp.FINGER_CLOSED)


@pytest.mark.parametrize(
  "kwargs, msg",
  [
    ({"object": "anvil"}, "unknown object 'anvil'"),
    ({"ctrl_dt": 0.021}, "multiple of sim_dt"),
    ({"friction_range": (0.5, 0.1)}, "friction_range"),
    ({"mass_range_g": (-1.0, 100.0)}, "mass_range_g"),
    ({"episode_steps": 0}, "episode_steps"),
    ({"obs_delay_steps": -1}, "obs_delay_steps"),
    ({"grip_close_s": float("nan")}, "grip_close_s"),
    ({"tilt_shaping": -1.0}, "tilt_shaping"),
    ({"shaping_discount": 0.0}, "shaping_discount"),
    ({"solver_tolerance": -1e-6}, "solver_tolerance"),
    # round() of an infinite ratio raised OverflowError, a huge finite one compiled for minutes
    ({"ctrl_dt": 1e300, "sim_dt": 1e-300}, r"= inf physics steps a control step, more than 1000"),
    ({"sim_dt": 1e-30}, r"= 2e\+28 physics steps a control step, more than 1000"),
    ({"c_ls_iterations": -5}, "c_ls_iterations must be >= 1, got -5"),
    ({"obs_delay_steps": 100_000}, r"obs_delay_steps 100000 is longer than an episode \(150\)"),
    ({"goal_max_mm": 1e9}, "goal_max_mm 1000000000.0 must be below drop_distance_mm 200.0"),
    # The cuboid leaves the pads at 135 mm: a goal whose grip window reaches past it is refused.
    ({"goal_max_mm": 126.0}, r"plus grip_radius_mm 10.0 must be below 135 mm, where the cuboid"),
    # 20 ms steps made MuJoCo's contacts unstable (the object thrown 17 cm off the palm).
    ({"sim_dt": 0.02}, r"sim_dt must be <= 0.01 s, got 0.02"),
    ({"solver_iterations": 0}, "solver_iterations must be >= 1, got 0"),
    # A goal within the grip radius of the start is gripped at once; nothing slides.
    ({"goal_min_mm": 10.0}, r"goal_min_mm 10.0 must be above grip_radius_mm 10.0: a goal"),
    ({"goal_min_mm": 0.0, "goal_max_mm": 0.0}, "goal_min_mm 0.0 must be above grip_radius_mm"),
    # Above tan(wrist limit) the object never slides (bench/experiments/env_limits.py).
    ({"friction_range": (0.1, 1.25)}, r"highest static friction, 1.25 .* = 1.210: the object"),
    (
      {"friction_range": (0.3, 0.5), "static_friction_ratio_range": (1.0, 2.5)},
      r"highest static friction, 1.25 \(friction_range x static_friction_ratio_range\)",
    ),
    ({"wrist_limit_rad": 0.25}, r"highest static friction, 0.3 .* tan\(wrist_limit_rad 0.25\)"),
    ({"ls_iterations": 0}, "ls_iterations must be >= 1, got 0"),
    ({"episode_steps": 150.5}, "episode_steps must be an integer, got 150.5"),
    ({"obs_delay_steps": 1.5}, "obs_delay_steps must be an integer, got 1.5"),
    (
      {"success_after_grip": True, "settle_steps": 150},
      "settle_steps 150 must be below episode_steps 150 with success_after_grip",
    ),
  ],
)
def test_config_rejects_bad_values(kwargs, msg):
  with pytest.raises(ValueError, match=msg):
    EnvConfig(**kwargs)


def test_config_limits_accept_their_edges():
  # Just inside the friction-angle and grip-radius limits is a valid task.
  EnvConfig(friction_range=(0.1, 1.2), goal_min_mm=10.5)
  EnvConfig(friction_range=(0.3, 0.4), static_friction_ratio_range=(1.0, 3.0))


@pytest.mark.parametrize(
  "d, msg",
  [
    ({"epochs": 2.5}, r"TrainConfig.epochs must be int, got 2.5"),
    ({"seeds": 1.0}, r"TrainConfig.seeds must be int, got 1.0"),
    ({"preset": "nonsense"}, "unknown preset 'nonsense'"),
    ({"seed": 2**63}, r"seed must be in \[0, 2146483644\), got 9223372036854775808"),
    ({"net": {"policy_hidden": [128.7]}}, r"net.policy_hidden must be tuple\[int, ...\]"),
    ({"net": {"obs_clip": 1e39}}, "obs_clip must be a finite number >= 0, got 1e"),
    ({"env": {"obs_velocities": "yes"}}, "env.obs_velocities must be bool, got 'yes'"),
    ({"env": {"friction_range": [0.1]}}, r"env.friction_range must be tuple\[float, float\]"),
    ({"ppo": 3}, "ppo must be a JSON object, got int"),
    ({"bogus": 1}, r"unknown TrainConfig fields: \['bogus'\]"),
  ],
)
def test_run_config_json_rejects_mistyped_fields(d, msg):
  # A run's config.json (TrainConfig.from_dict): a float where an int belongs had passed and
  # failed deep inside training; each field's JSON type is checked and named.
  from regrasp_mjx.config import TrainConfig

  with pytest.raises(ValueError, match=msg):
    TrainConfig.from_dict(d)
  # What to_dict writes comes back as it was (ints where floats belong are floats' values).
  cfg = TrainConfig.gpu()
  assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
  assert TrainConfig.from_dict({"ppo": {"learning_rate": 1}}).ppo.learning_rate == 1.0


def test_solver_settings_reach_the_model():
  """Iterations, line-search steps and tolerance land in the model MJX and the C twin build on;
  the default tolerance is MuJoCo's own, so the model is the asset's unless asked."""
  m = mdp.configured_model(EnvConfig(solver_iterations=7, solver_tolerance=1e-6), 4)
  assert (m.opt.iterations, m.opt.ls_iterations, m.opt.tolerance) == (7, 4, pytest.approx(1e-6))
  from regrasp_mjx import assets

  assert mdp.configured_model(CFG, 10).opt.tolerance == assets.load_model("cuboid").opt.tolerance


def test_mjx_step_on_a_hand_built_state(cuboid_env, vstep):
  """Reward and observation of the jitted MJX step for objects placed by hand (batch of 4)."""
  import jax

  env = cuboid_env
  tasks = jax.vmap(lambda k: env.reset_task(k, friction=0.3, mass_g=156.0, goal_mm=40.0))(
    jax.random.split(jax.random.PRNGKey(0), 4)
  )
  # O_p = 5 mm (level wrist: it stays) and -165 mm (205 mm from the goal: dropped).
  y = jnp.array([0.005, 0.005, -0.165, 0.005])
  tasks = tasks.replace(
    data=tasks.data.replace(qpos=tasks.data.qpos.at[:, env.ids.object_y_qpos].set(y))
  )
  tasks, reward, done, metrics = vstep(tasks, jnp.array([1, 0, 0, 2], jnp.int32))
  o = np.array(jax.vmap(env.object_mm)(tasks))
  assert o[0] == pytest.approx(5.0, abs=0.1)
  assert float(reward[0]) == pytest.approx(-(40.0 - o[0]), abs=1e-3)
  assert float(done[0]) == 0.0
  np.testing.assert_allclose(np.array(tasks.wrist_target), [0.01, 0.0, 0.0, -0.01], atol=1e-7)
  obs = np.array(jax.vmap(env._observe)(tasks))
  np.testing.assert_allclose(obs[0, 1:], [o[0], 40.0, 40.0 - o[0]], atol=1e-3)
  # Dropped: reward -(1 - 1) * 205 - 10000 * 1 = -10000, done.
  assert (
    float(reward[2]) == -10000.0 and float(done[2]) == 1.0 and float(metrics["dropped"][2]) == 1.0
  )
