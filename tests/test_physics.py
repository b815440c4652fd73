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
