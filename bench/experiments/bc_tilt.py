"""Why the BC policy fails at mu 0.5: how far it tilts, against how far the demonstrations did.

Prints, for each shipped demonstration, the wrist angle when the object first moved 1 mm and the
largest tilt; then a policy's greedy episodes on the MuJoCo C twin (150 g, goals +-40 mm) at
mu 0.1, 0.3 and 0.5: success, largest tilt, final position and the last actions. The object
starts to slide where tan(tilt) exceeds mu (0.46 rad at mu 0.5).

  python bench/experiments/bc_tilt.py [--policy policies/paper_bc.npz]
"""

from __future__ import annotations

import argparse

import numpy as np

from regrasp_mjx import demos
from regrasp_mjx.config import EnvConfig
from regrasp_mjx.deploy.policy import load_policy
from regrasp_mjx.sim import RegraspSim


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--policy", default="policies/paper_bc.npz")
  args = parser.parse_args()
  d = demos.load(demos.DEFAULT_DEMOS)
  print("demonstrations (mu, mass): wrist when the object had moved 1 mm; largest |wrist|")
  ends = np.cumsum(d.episode_lengths)
  for i, (start, end) in enumerate(zip(ends - d.episode_lengths, ends, strict=True)):
    wrist, pos = d.obs[start:end, 0], d.obs[start:end, 1]
    k = int(np.argmax(np.abs(pos) > 1.0))
    print(
      f"  {i}: ({d.friction[i]:.2f}, {d.mass_g[i]:.0f} g) {wrist[k]:+.3f} rad at step {k}; "
      f"{np.abs(wrist).max():.3f} rad"
    )
  policy = load_policy(args.policy)
  print(f"{args.policy}, greedy, 150 g, on the MuJoCo C twin:")
  for mu in (0.1, 0.3, 0.5):
    sim = RegraspSim(EnvConfig(), seed=0)
    for goal in (40.0, -40.0):
      obs = sim.reset(goal_mm=goal, friction=mu, mass_g=150.0)
      wrist, actions = [], []
      while True:
        action = int(np.argmax(policy.logits(obs)))
        r = sim.step(action)
        obs = r.obs
        wrist.append(sim.wrist_rad)
        actions.append(action)
        if r.done:
          break
      print(
        f"  mu {mu} goal {goal:+.0f} mm: success {bool(r.success)}, {len(wrist)} steps, largest "
        f"|wrist| {np.abs(wrist).max():.3f} rad (sliding needs {np.arctan(mu):.3f}), object "
        f"at {sim.object_mm:+.1f} mm, last actions {actions[-5:]}"
      )


if __name__ == "__main__":
  main()
