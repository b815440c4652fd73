"""PPO's first updates, one at a time: each update's approximate KL, entropy and the normalizer.

Trains PPO of a preset (K = 2000 tilt shaping, one update per jitted epoch, so every update's
metrics come back) and prints, per update, the last minibatch's approximate KL and entropy and
the running normalizer's std of the four observations afterwards (wrist rad, object mm, goal
mm, distance mm). BENCHMARKS.md ("PPO's learning rate at large batches", the gaussian head's
paragraph) gives what it showed on the 2-core CPU.

  python bench/experiments/first_updates_kl.py cpu gaussian
  python bench/experiments/first_updates_kl.py cpu categorical --updates 4
  python bench/experiments/first_updates_kl.py cpu gaussian --std-floor
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import numpy as np


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("preset", choices=("cpu", "gpu", "paper"))
  p.add_argument("head", choices=("categorical", "gaussian"))
  p.add_argument("--updates", type=int, default=4, help="updates to run (default 4)")
  p.add_argument("--tilt-shaping", type=float, default=2000.0, help="K (default 2000)")
  p.add_argument("--std-floor", action="store_true", help="NetConfig.obs_std_floor on")
  args = p.parse_args()

  from regrasp_mjx import cmdline

  cmdline.xla_flags(gpu_compile=False)  # CPU_FLAGS as train.py sets them
  from regrasp_mjx import training
  from regrasp_mjx.config import PRESETS

  cfg = PRESETS[args.preset](algo="ppo")
  cfg = dataclasses.replace(
    cfg,
    updates_per_epoch=1,
    net=dataclasses.replace(cfg.net, policy_head=args.head, obs_std_floor=args.std_floor),
    env=dataclasses.replace(cfg.env, tilt_shaping=args.tilt_shaping),
  )
  trainer = training.make_trainer(cfg)
  ts = training.jit_init(trainer)(training.seed_keys(cfg))
  epoch = jax.jit(training.over_seeds(trainer.epoch, cfg.seeds, cfg.num_envs))
  print(
    f"{args.preset} preset PPO, {args.head} head, {cfg.num_envs} envs x {cfg.unroll_length}, "
    f"obs_std_floor {args.std_floor}"
  )
  print("update  approx_kl  entropy  normalizer std (wrist rad, object mm, goal mm, distance mm)")
  for u in range(1, args.updates + 1):
    ts, m = jax.device_get(epoch(ts))
    std = np.asarray(ts.normalizer.std)[0]
    kl, ent = float(m["ppo/approx_kl"][0]), float(m["ppo/entropy"][0])
    print(f"{u:6d}  {kl:9.4g}  {ent:7.3f}  {np.array2string(std[:4], precision=4)}")


if __name__ == "__main__":
  main()
