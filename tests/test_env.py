"""The batched MJX environment: randomization in one batch, non-finite guard, delay and noise,
and the Brax PPO peer baseline through the continuous-action adapter."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from regrasp_mjx import mdp
from regrasp_mjx.config import EnvConfig
from regrasp_mjx.env import RegraspEnv


def test_friction_and_mass_vary_within_one_batch(cuboid_env, mjx_trajectories):
  """In one vmapped program, mu 0.1 slides at 0.25 rad while mu 0.5 sticks, at 100 and 200 g."""
  y = {k: mjx_trajectories[k][0][24] for k in mjx_trajectories if k.startswith("vary_")}
  assert y["vary_0.1_100"] < -20 and y["vary_0.1_200"] < -20, y  # slides towards -y
  assert abs(y["vary_0.5_100"]) < 1 and abs(y["vary_0.5_200"]) < 1, y
  # Coulomb sliding does not depend on mass: the two mu-0.1 objects slide alike, up to the
  # soft wrist servo deflecting more under the heavier load (measured 2.5%).
  assert y["vary_0.1_100"] == pytest.approx(y["vary_0.1_200"], rel=0.05)
  env = cuboid_env
  # ... which also holds if the mass never reaches MJX, so weigh the sticking mu-0.5 objects: the
  # servo (stiffness kp, target 0.25 rad) deflects under the object's gravity torque about the
  # wrist axis, m g (z sin(theta) - y cos(theta)) with (y, z) its centre of mass in the hand
  # frame. The hand's own torque is common to both, so the 200 g - 100 g deflection is the
  # difference of the two objects' torques over kp: measured 0.768 mrad, predicted 0.772. Had
  # the mass not reached the physics, the two rollouts would be identical and differ by 0.
  m = env.mj_model
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)  # at qpos0 the hand frame is the world frame
  y0, z = d.xipos[env.ids.object_body, 1:]
  kp = m.actuator_gainprm[env.ids.wrist_act, 0]
  defl, torque = {}, {}
  for grams in (100, 200):
    y_mm, w = mjx_trajectories[f"vary_0.5_{grams}"]
    theta, y_obj = float(w[-50:].mean()), y0 + float(y_mm[-50:].mean()) / 1000.0
    defl[grams] = theta - 0.25
    torque[grams] = grams / 1000.0 * 9.81 * (z * np.sin(theta) - y_obj * np.cos(theta))
  assert defl[200] - defl[100] == pytest.approx((torque[200] - torque[100]) / kp, rel=0.05), defl
  task = env.reset_task(jax.random.PRNGKey(0), friction=0.5, mass_g=200.0)
  np.testing.assert_allclose(float(env.model(task).body_mass[env.ids.object_body]), 0.2, rtol=1e-6)


def test_inertia_follows_mass():
  from regrasp_mjx import assets

  m = assets.load_model("hammer")
  ids, base = mdp.model_ids(m), mdp.base_params(m)
  p = mdp.randomize(base, ids, 0.2, 510.0, np)  # twice the nominal 255 g
  b = ids.object_body
  np.testing.assert_allclose(p.body_inertia[b], 2 * base.body_inertia[b], rtol=1e-6)
  np.testing.assert_allclose(p.body_mass[b], 0.510, rtol=1e-6)
  assert np.allclose(p.geom_friction[list(ids.object_geoms), 0], 0.2)
  pj = mdp.randomize(base, ids, jnp.float32(0.2), jnp.float32(510.0), jnp)
  for a, c in zip(p, pj, strict=True):
    np.testing.assert_allclose(np.array(c), a, rtol=1e-5)


def test_nonfinite_state_ends_episode_with_finite_reward(cuboid_env, vstep):
  env = cuboid_env
  keys = jax.random.split(jax.random.PRNGKey(1), 4)
  tasks = jax.vmap(env.reset_task)(keys)
  qvel = tasks.data.qvel.at[2, 0].set(jnp.nan)
  tasks = tasks.replace(data=tasks.data.replace(qvel=qvel))
  tasks, reward, done, metrics = vstep(tasks, jnp.zeros(4, jnp.int32))
  assert np.isfinite(np.array(reward)).all()
  np.testing.assert_array_equal(np.array(done), [0, 0, 1, 0])
  np.testing.assert_array_equal(np.array(metrics["nonfinite"]), [0, 0, 1, 0])
  assert float(metrics["success"][2]) == 0.0
  obs = jax.vmap(env._observe)(tasks)
  assert np.isfinite(np.array(obs)).all()
  # The C twin ends such an episode alike, its metrics masked as MJX's (distance 0, not |goal|).
  from regrasp_mjx.sim import RegraspSim

  twin = RegraspSim(env.cfg, seed=1)
  twin.reset(goal_mm=40.0)
  twin.d.qvel[0] = np.nan
  r = twin.step(0)
  assert r.done and r.nonfinite and not r.success and r.reward == 0.0 and r.distance_mm == 0.0, r
  assert float(metrics["distance_mm"][2]) == 0.0 and np.isfinite(r.obs).all()


def test_observation_delay_and_noise():
  cfg = EnvConfig(obs_delay_steps=3, obs_noise_mm=2.0)
  env = RegraspEnv(cfg)

  def run(key):
    task = env.reset_task(key, friction=0.1, mass_g=156.0, goal_mm=1000.0)
    q = task.data.qpos.at[env.ids.wrist_qpos].set(0.3)
    task = task.replace(data=task.data.replace(qpos=q), wrist_target=jnp.float32(0.3))

    def body(t, _):
      t, *_ = env.step_task(t, 0)
      return t, (env._observe(t)[1], env.object_mm(t))

    return jax.lax.scan(body, task, None, length=30)[1]

  obs_o, true_o = map(np.array, jax.jit(run)(jax.random.PRNGKey(0)))
  # The observation lags the truth by 3 control steps, plus 2 mm noise.
  err = obs_o[3:] - true_o[:-3]
  assert 1.0 < err.std() < 3.0 and abs(err.mean()) < 1.0
  assert np.abs(obs_o[3:] - true_o[3:]).mean() > np.abs(err).mean()


def test_brax_ppo_trains_through_the_adapter():
  """Brax's own PPO runs on the environment unchanged (tiny budget: it runs, not that it learns)."""
  from regrasp_mjx import brax_adapter

  brax_adapter.install_device_put_replicated()
  from brax.training.agents.ppo import train as ppo

  env = brax_adapter.make_brax_env(EnvConfig())
  assert env.action_size == 1
  make_inference_fn, params, metrics = ppo.train(
    environment=env,
    num_timesteps=512,
    episode_length=20,
    num_envs=4,
    batch_size=4,
    num_minibatches=2,
    unroll_length=8,
    num_updates_per_batch=1,
    num_evals=1,
    num_eval_envs=4,
    seed=0,
    reward_scaling=0.001,
  )
  assert "eval/episode_success" in metrics
  policy = make_inference_fn(params, deterministic=True)
  state = jax.jit(env.reset)(jax.random.PRNGKey(0))
  action, _ = policy(state.obs, jax.random.PRNGKey(1))
  assert action.shape == (1,) and -1.0 <= float(action[0]) <= 1.0


def test_replicated_state_keeps_the_sharding_of_brax_pmap_outputs():
  """Brax's evaluator and training step are jitted over the replicated state and over their own
  pmapped outputs: unless both carry one sharding, each mix compiles them again (the shim's old
  mesh axis name did, BENCHMARKS.md "Brax's recompilations")."""
  from regrasp_mjx import brax_adapter

  brax_adapter.install_device_put_replicated()
  from brax.training.agents.ppo import train as ppo

  state = {"w": jnp.ones((3,)), "count": jnp.zeros(())}
  rep = jax.device_put_replicated(state, jax.local_devices()[:1])
  stepped = jax.pmap(lambda t: jax.tree.map(lambda a: a + 1, t), axis_name=ppo._PMAP_AXIS_NAME)(rep)
  for a, b in zip(jax.tree.leaves(rep), jax.tree.leaves(stepped), strict=True):
    assert a.sharding == b.sharding
  f = jax.jit(lambda t: t["w"].sum() + t["count"])
  unpmap = lambda t: jax.tree.map(lambda a: a.addressable_shards[0].data.squeeze(0), t)  # noqa: E731
  f(unpmap(rep))
  f(unpmap(stepped))
  assert f._cache_size() == 1


def test_continuous_mapping():
  from regrasp_mjx.brax_adapter import continuous_to_discrete

  a = continuous_to_discrete(jnp.array([[-1.0], [-0.34], [-0.2], [0.0], [0.3], [0.34], [1.0]]))
  np.testing.assert_array_equal(np.array(a), [2, 2, 0, 0, 0, 1, 1])


def test_brax_state_interface(cuboid_env):
  env = cuboid_env
  reset = jax.jit(env.reset)
  state = reset(jax.random.PRNGKey(0))
  assert state.obs.shape == (4,) and env.observation_size == 4 and env.action_size == 3
  # step_autoreset (one program for env.step and the restart): a running episode goes on.
  step = jax.jit(env.step_autoreset)
  nxt, state2 = step(state, jnp.int32(1), jax.random.PRNGKey(5))
  assert set(state2.metrics) >= {"success", "dropped", "reward/distance", "reward/drop"}
  assert float(state2.pipeline_state.wrist_target) == pytest.approx(0.01)
  assert float(state2.done) == 0 and float(nxt.pipeline_state.wrist_target) == pytest.approx(0.01)
  # The episode's last step: the stepped state keeps the finished episode (truncated, its goal),
  # the next one is reset(key)'s, its info too (it had kept the old goal and the truncation).
  last = state.replace(pipeline_state=state.pipeline_state.replace(step=jnp.int32(149)))
  nxt, stepped = step(last, jnp.int32(1), jax.random.PRNGKey(5))
  fresh = reset(jax.random.PRNGKey(5))
  assert float(stepped.done) == 1 and float(stepped.info["truncation"]) == 1
  assert float(stepped.info["goal_mm"]) == float(state.info["goal_mm"])
  assert float(fresh.info["goal_mm"]) != float(state.info["goal_mm"])
  for k in ("truncation", "goal_mm"):
    assert float(nxt.info[k]) == float(fresh.info[k]), k
  np.testing.assert_array_equal(np.array(nxt.obs), np.array(fresh.obs))
  assert int(nxt.pipeline_state.step) == 0 and float(nxt.pipeline_state.wrist_target) == 0
  with pytest.raises(ValueError, match="unknown EnvConfig fields"):
    EnvConfig.from_dict({**dataclasses.asdict(EnvConfig()), "bogus": 1})


def test_tilt_shaping_in_mjx_and_the_twin():
  # k (Phi(s') - Phi(s)) with Phi = k W_target d: +k * 0.01 for each step towards the goal
  # (+40 mm: action 2), -k * 0.01 back. The object sticks at these angles (mu 0.3), so d stays.
  from regrasp_mjx.sim import RegraspSim

  cfg = EnvConfig(tilt_shaping=1000.0)
  env = RegraspEnv(cfg)
  actions = [2] * 8 + [1] * 3 + [0] * 2
  expect = [10.0] * 8 + [-10.0] * 3 + [0.0] * 2
  task = env.reset_task(jax.random.PRNGKey(0), friction=0.3, mass_g=156.0, goal_mm=40.0)
  step = jax.jit(env.step_task)
  twin = RegraspSim(cfg)
  twin.reset(goal_mm=40.0, friction=0.3, mass_g=156.0)
  got_mjx, got_twin = [], []
  for a in actions:
    task, reward, _, metrics = step(task, jnp.int32(a))
    got_mjx.append(float(metrics["reward/shaping"]))
    np.testing.assert_allclose(float(reward), metrics["reward/distance"] + got_mjx[-1], atol=1e-3)
    r = twin.step(a)
    got_twin.append(r.reward + r.distance_mm)
  np.testing.assert_allclose(got_mjx, expect, atol=1e-3)
  np.testing.assert_allclose(got_twin, expect, atol=1e-4)
