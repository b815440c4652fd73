"""MJX and MuJoCo C agree on a trajectory of the same model and actions.

Tolerances: the wrist angle within 4 mrad (measured 2.7) and the object within 3 mm (measured 1.8) over 1.6 s of tilting and
sliding. The two differ in solver line-search iterations (10 in MJX, 50 in C, which is unstable
with fewer) and in float32 vs float64, so breakaway can shift by a step.
"""

import numpy as np
from conftest import TWIN_ACTIONS

from regrasp_mjx.config import EnvConfig
from regrasp_mjx.sim import RegraspSim


def test_mjx_matches_mujoco_c(mjx_trajectories):
  n = len(TWIN_ACTIONS)
  y_mjx, w_mjx = (x[:n] for x in mjx_trajectories["twin"])
  sim = RegraspSim(EnvConfig())
  sim.reset(goal_mm=-1000.0, friction=0.3, mass_g=156.0)
  y_c, w_c = [], []
  for a in TWIN_ACTIONS:
    sim.step(int(a))
    y_c.append(sim.object_mm)
    w_c.append(sim.wrist_rad)
  y_c, w_c = np.array(y_c), np.array(w_c)
  assert np.abs(y_c).max() > 20.0, "the trajectory must include sliding to be a real check"
  np.testing.assert_allclose(w_mjx, w_c, atol=4e-3)
  np.testing.assert_allclose(y_mjx, y_c, atol=3.0)
