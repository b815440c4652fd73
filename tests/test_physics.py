"""Coulomb friction from a real contact: stiction below the friction angle, sliding above it.

Acceptance of the environment: for mu in {0.1, 0.3, 0.5} on the cuboid, held at atan(mu) - 0.05
rad for 3 s the object creeps less than CREEP_MJX_MM (MJX) or CREEP_C_MM (the C twin); held at
atan(mu) + 0.05 rad it slides > 50 mm within 3 s, with an acceleration within ACCEL_REL of
g (sin(theta) - mu cos(theta)). theta is the wrist angle the servo actually holds (a soft servo
deflects by about 3 mrad under the object's load).
"""

import numpy as np
import pytest

from regrasp_mjx.config import EnvConfig
from regrasp_mjx.sim import RegraspSim

G = 9.81
MUS = (0.1, 0.3, 0.5)
STEPS = 150  # 3 s at 50 Hz
# Goals are put out of reach so that the grip never closes during these holds.
FAR_MM = 1000.0
# Bounds are the worst cases measured with these exact setups, plus a margin.
# MJX crept 0.044, 0.214 and 0.204 mm at mu 0.1, 0.3 and 0.5; the C twin 0.044, 0.214 and
# 0.360 mm, and 0.108 (box palm) and 0.168 mm (sim_dt 0.002) at mu 0.3.
CREEP_MJX_MM = 0.3
CREEP_C_MM = 0.5
# The fitted accelerations were 0.3-1.8% below g (sin(theta) - mu cos(theta)) in both.
ACCEL_REL = 0.03


def _fit_acceleration(t, y_mm, wrist, mu):
  """Least-squares y = y0 + v0 t + a t^2 / 2 while the object is on the palm (|y| < 80 mm)."""
  sel = (t > 0.05) & (np.abs(y_mm) < 80)
  assert sel.sum() >= 5, "too few samples on the palm to fit an acceleration"
  c = np.polyfit(t[sel], y_mm[sel] / 1000.0, 2)
  theta = wrist[sel].mean()
  return -2 * c[0], G * (np.sin(theta) - mu * np.cos(theta))


def test_mjx_stiction_and_sliding(mjx_trajectories):
  t = np.arange(1, STEPS + 1) * 0.02
  for mu in MUS:
    y, _ = mjx_trajectories[f"hold_below_{mu}"]
    assert np.abs(y).max() < CREEP_MJX_MM, (
      f"mu {mu}: crept {np.abs(y).max():.3f} mm below the friction angle"
    )
    y, w = mjx_trajectories[f"hold_above_{mu}"]
    assert np.abs(y).max() > 50.0, f"mu {mu}: slid only {np.abs(y).max():.1f} mm above it"
    a, a_ref = _fit_acceleration(t, y, w, mu)
    assert a == pytest.approx(a_ref, rel=ACCEL_REL), f"mu {mu}: a {a:.3f} vs {a_ref:.3f}"


@pytest.mark.parametrize(
  "mu, palm, sim_dt",
  [
    (0.1, "pads", 0.004),
    (0.3, "pads", 0.004),
    (0.5, "pads", 0.004),
    (0.3, "box", 0.002),
    (0.3, "pads", 0.002),
  ],
)
def test_c_twin_stiction_and_sliding(mu, palm, sim_dt):
  sim = RegraspSim(EnvConfig(friction_range=(mu, mu), palm=palm, sim_dt=sim_dt))
  for d, slides in ((-0.05, False), (0.05, True)):
    sim.reset(goal_mm=FAR_MM)
    theta = float(np.arctan(mu) + d)
    sim.d.qpos[sim.ids.wrist_qpos] = theta
    sim.set_wrist_target(theta)
    ys, ws = [], []
    for _ in range(STEPS):
      sim.step(None)
      ys.append(sim.object_mm)
      ws.append(sim.wrist_rad)
    ys, ws = np.array(ys), np.array(ws)
    if not slides:
      assert np.abs(ys).max() < CREEP_C_MM, f"crept {np.abs(ys).max():.3f} mm"
    else:
      assert np.abs(ys).max() > 50.0
      a, a_ref = _fit_acceleration(np.arange(1, STEPS + 1) * 0.02, ys, ws, mu)
      assert a == pytest.approx(a_ref, rel=ACCEL_REL), f"a {a:.3f} vs {a_ref:.3f}"


def test_normal_force_follows_mass_times_g_cos_theta():
  """The palm contact, not a joint, carries the weight: sum of normal forces = m g cos(theta)."""
  import mujoco

  sim = RegraspSim(EnvConfig(friction_range=(0.5, 0.5), mass_range_g=(200.0, 200.0)))
  theta = 0.3
  sim.d.qpos[sim.ids.wrist_qpos] = theta
  sim.set_wrist_target(theta)
  for _ in range(25):
    sim.step(None)
  f = np.zeros(6)
  normal = 0.0
  for i in range(sim.d.ncon):
    mujoco.mj_contactForce(sim.m, sim.d, i, f)
    normal += f[0]
  assert normal == pytest.approx(0.2 * G * np.cos(sim.wrist_rad), rel=0.02)


# Static above sliding friction (EnvConfig.static_friction_ratio_range): sliding friction 0.3,
# static 1.25 x (0.375). The wrist tilts from level at the policy's 0.01 rad per step to tan(theta)
# = 0.34 and holds: the object sticks (with one coefficient, ratio 1, it slides). Tilted past
# atan(0.375) it breaks away and accelerates against the sliding friction, g (sin(theta) - 0.3
# cos(theta)), fitted over the hold. (Set to the angle at once instead, the contact's jolt moves
# the object past SLIP_MM_S on the first step, and it breaks away.)
STICK_SLIP_MU = 0.3
# Measured in MJX and the C twin alike (to 1e-5): 0.467 against 0.482 m/s^2 at tan(theta) 0.34
# with ratio 1 (a small drive, so 3.2 % low), 1.293 against 1.300 past the breakaway.
STICK_SLIP_ACCEL_ABS = 0.02
STICK_SLIP_CASES = {  # name: (tilt steps of 0.01 rad, static ratio)
  "between_1.25": (33, 1.25),
  "between_1": (33, 1.0),
  "above_1.25": (41, 1.25),
}


def _check_stick_slip(name, ramp, ys, ws, creep_mm):
  if name == "between_1.25":
    assert np.abs(ys).max() < creep_mm, f"{name}: crept {np.abs(ys).max():.3f} mm while sticking"
    return
  assert np.abs(ys).max() > 50.0, f"{name}: slid only {np.abs(ys).max():.1f} mm"
  t = np.arange(STEPS - ramp) * 0.02
  a, a_ref = _fit_acceleration(t, ys[ramp:], ws[ramp:], STICK_SLIP_MU)
  assert a == pytest.approx(a_ref, rel=ACCEL_REL, abs=STICK_SLIP_ACCEL_ABS), (
    f"{name}: a {a:.3f} vs {a_ref:.3f}"
  )


def test_mjx_static_above_sliding_friction():
  import jax
  import jax.numpy as jnp

  from regrasp_mjx.env import RegraspEnv

  env = RegraspEnv(EnvConfig(static_friction_ratio_range=(1.0, 3.0)))
  ramps, ratios = zip(*STICK_SLIP_CASES.values(), strict=True)
  actions = jnp.array([[1] * n + [0] * (STEPS - n) for n in ramps], jnp.int32)

  def play(acts, ratio, key):
    task = env.reset_task(key, friction=STICK_SLIP_MU, mass_g=156.0, goal_mm=FAR_MM)
    task = task.replace(static_ratio=ratio)

    def body(t, a):
      t, *_ = env.step_task(t, a)
      return t, (env.object_mm(t), env.wrist_rad(t), t.sticking)

    return jax.lax.scan(body, task, acts)[1]

  ys, ws, sticking = jax.jit(jax.vmap(play, in_axes=(0, 0, None)))(
    actions, jnp.array(ratios, jnp.float32), jax.random.PRNGKey(0)
  )
  for i, (name, (ramp, _)) in enumerate(STICK_SLIP_CASES.items()):
    _check_stick_slip(name, ramp, np.asarray(ys[i]), np.asarray(ws[i]), CREEP_MJX_MM)
  assert bool(sticking[0].all()), "the held object left the sticking state"
  assert not bool(sticking[2, -1]), "the sliding object is still in the sticking state"


def test_c_twin_static_above_sliding_friction():
  cfg = EnvConfig(friction_range=(STICK_SLIP_MU,) * 2, static_friction_ratio_range=(1.0, 3.0))
  sim = RegraspSim(cfg)
  for name, (ramp, ratio) in STICK_SLIP_CASES.items():
    sim.reset(goal_mm=FAR_MM)
    sim.static_ratio = ratio
    ys, ws = [], []
    for i in range(STEPS):
      sim.step(1 if i < ramp else 0)
      ys.append(sim.object_mm)
      ws.append(sim.wrist_rad)
    _check_stick_slip(name, ramp, np.array(ys), np.array(ws), CREEP_C_MM)
    assert sim.sticking == (name == "between_1.25"), f"{name}: sticking {sim.sticking}"


def test_static_friction_ratio_is_drawn_per_episode_and_checked():
  sim = RegraspSim(EnvConfig(static_friction_ratio_range=(1.1, 1.5)), seed=3)
  draws = []
  for _ in range(20):
    sim.reset()
    draws.append(sim.static_ratio)
  assert 1.1 <= min(draws) < max(draws) <= 1.5
  # Without a range the twin's draws are those of before the option (goals, frictions).
  a, b = RegraspSim(EnvConfig(), seed=3), RegraspSim(EnvConfig(), seed=3)
  assert a.goal_mm == b.goal_mm and a.static_ratio == 1.0
  for bad in ((0.9, 1.2), (1.5, 1.2), (1.0, 3.5)):
    with pytest.raises(ValueError, match="static_friction_ratio_range must satisfy"):
      EnvConfig(static_friction_ratio_range=bad)


@pytest.mark.parametrize("palm", ["pads", "box"])
def test_an_object_that_slides_off_the_palm_is_dropped_there(palm):
  # Past support_mm the object touches no palm surface and falls: the step that takes it there
  # is dropped, though it is still within the paper's 200 mm of the goal. Before, the episode
  # went on; an object tilted off the -y end and swung back on its slide joints as the wrist
  # tilted the other way ended "gripped at the goal" 271 mm below the palm.
  cfg = EnvConfig(palm=palm, episode_steps=400)
  sim = RegraspSim(cfg, seed=0)
  sim.reset(goal_mm=30.0, friction=0.3, mass_g=156.0)
  z = []
  for _ in range(400):
    sim.set_wrist_target(0.31)  # above the friction angle: it slides towards -y
    r = sim.step(None)
    z.append(abs(1000 * sim.d.qpos[sim.ids.object_z_qpos]))
    if r.done:
      break
  assert r.done and r.dropped and not r.success, r
  assert -sim.object_mm > cfg.support_mm and r.distance_mm < cfg.drop_distance_mm, r
  assert max(z[:-1]) < 5.0  # on the palm until the step it left it
  # Short of support_mm it rests on the palm: placed 10 mm inside and held level.
  sim.reset(goal_mm=30.0, friction=0.3, mass_g=156.0)
  sim.d.qpos[sim.ids.object_y_qpos] = (-cfg.support_mm + 10) / 1000.0
  for _ in range(10):
    r = sim.step(0)  # 0: hold
  assert not r.dropped and abs(1000 * sim.d.qpos[sim.ids.object_z_qpos]) < 1.0
