"""What EnvConfig's limits refuse, on the C twin (`regrasp_mjx.sim.RegraspSim`): configurations
past the checks, built by setting the frozen fields after a valid construction.

- ``sim_dt``: the cuboid held 0.05 rad below its friction angle (mu 0.3) for 150 control
  steps, at 4, 10 and 20 ms physics steps (EnvConfig's limit: 10 ms);
- ``solver_iterations`` 0 against 10: the object's height after 0.5 s held level;
- the wrist dof's ``dof_invweight0`` that ``mdp.randomize`` leaves, against ``mj_setConst``'s,
  for the cuboid at 2 kg;
- friction about tan(wrist_limit_rad) = 1.21: each object tilted by action 1 to the limit and
  held there, 400 control steps (8 s) or until the grip (EnvConfig refuses friction from 1.21).

  python bench/experiments/env_limits.py
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from regrasp_mjx import mdp
from regrasp_mjx.config import EnvConfig
from regrasp_mjx.sim import RegraspSim


def unchecked(**fields) -> EnvConfig:
  """An EnvConfig with ``fields`` set past its checks (the frozen dataclass's own setter)."""
  cfg = EnvConfig(episode_steps=1000)
  for name, value in fields.items():
    object.__setattr__(cfg, name, value)
  return cfg


def main() -> None:
  mu = 0.3
  for dt in (0.004, 0.01, 0.02):
    sim = RegraspSim(unchecked(sim_dt=dt))
    sim.reset(goal_mm=-40.0, friction=mu)
    sim.set_wrist_target(math.atan(mu) - 0.05)
    z_max = 0.0
    steps = 0
    while steps < 150:
      r = sim.step(None)
      steps += 1
      z_max = max(z_max, abs(1000 * sim.d.qpos[sim.ids.object_z_qpos]))
      if r.done:
        break
    print(
      f"sim_dt {dt}: after {steps} steps O_p {sim.object_mm:.2f} mm, max |z| {z_max:.1f} mm, "
      f"done {r.done}"
    )
  for iterations in (0, 10):
    sim = RegraspSim(unchecked(solver_iterations=iterations))
    for _ in range(25):
      sim.step(0)
    z = 1000 * sim.d.qpos[sim.ids.object_z_qpos]
    print(f"solver_iterations {iterations}: object z after 0.5 s {z:.1f} mm")
  cfg = EnvConfig()
  m = mdp.configured_model(cfg, 50)
  ids = mdp.model_ids(m)
  ours = mdp.randomize(mdp.base_params(m), ids, 0.3, 2000.0, np)
  ref = mdp.configured_model(cfg, 50)
  scale = 2.0 / m.body_mass[ids.object_body]
  ref.body_mass[ids.object_body] *= scale
  ref.body_inertia[ids.object_body] *= scale
  mujoco.mj_setConst(ref, mujoco.MjData(ref))
  print(
    f"wrist dof_invweight0 at 2 kg: randomize {ours.dof_invweight0[ids.wrist_dof]:.1f}, "
    f"mj_setConst {ref.dof_invweight0[ids.wrist_dof]:.1f}"
  )
  for obj in ("cuboid", "cylinder", "hammer"):
    for mu in (1.15, 1.2, 1.25):
      sim = RegraspSim(unchecked(object=obj, friction_range=(mu, mu)))
      sim.reset(goal_mm=-45.0, friction=mu)
      moved, steps = 0.0, 0
      while steps < 400:
        r = sim.step(1)
        steps += 1
        moved = max(moved, abs(sim.object_mm))
        if r.done:
          break
      print(
        f"{obj} friction {mu}: max |O_p| {moved:.2f} mm in {steps} steps, gripped {r.success}, "
        f"wrist {sim.wrist_rad:.3f} rad"
      )


if __name__ == "__main__":
  main()
