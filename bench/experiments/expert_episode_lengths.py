"""The scripted expert's longest episode per seed on the MuJoCo C twin, in both success definitions.

100 episodes per object and seed (seeds 0-2), friction U(0.1, 0.5), mass U(100, 200) g, random
goals; prints the longest episode per seed over all objects and the hammer's (EnvConfig's
``episode_steps`` docstring quotes them).

  python bench/experiments/expert_episode_lengths.py
"""

from regrasp_mjx import assets, expert
from regrasp_mjx.config import EnvConfig
from regrasp_mjx.sim import RegraspSim

RANDOMIZED = dict(friction_range=(0.1, 0.5), mass_range_g=(100.0, 200.0))
SEEDS = (0, 1, 2)


def longest(cfg: EnvConfig, seed: int, episodes: int = 100) -> int:
  sim = RegraspSim(cfg, seed=seed)
  most = 0
  for _ in range(episodes):
    sim.reset()
    n, done = 0, False
    while not done:
      done = sim.step(
        int(expert.expert_action(sim.object_mm, sim.goal_mm, sim.object_vel_mm_s))
      ).done
      n += 1
    most = max(most, n)
  return most


def main() -> None:
  for settle in (False, True):
    per = {
      (s, o): longest(EnvConfig(object=o, success_after_grip=settle, **RANDOMIZED), s)
      for s in SEEDS
      for o in assets.OBJECTS
    }
    overall = [max(v for (s, _), v in per.items() if s == k) for k in SEEDS]
    hammer = [per[(k, "hammer")] for k in SEEDS]
    print(f"{'settled' if settle else 'paper'}: longest per seed {overall}, hammer {hammer}")


if __name__ == "__main__":
  main()
