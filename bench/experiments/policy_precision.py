"""How often the sweep's jitted policy picks another action than the numpy runtime (float64, what
the robot's CPU runs), by matmul precision: ``evaluation.mlp_action`` as shipped (full float32
products) against the device's default precision (TF32 on an H100's float32 matmuls), for
each shipped policy, on N observations drawn over the task's ranges (wrist +-0.88 rad, object
+-135 mm, goal +-50 mm, distance |object - goal|; with velocities, object +-300 mm/s and wrist
+-1 rad/s).

  python bench/experiments/policy_precision.py [--n 2000000]
"""

from __future__ import annotations

import argparse
import glob
import json

import jax
import jax.numpy as jnp
import numpy as np

from regrasp_mjx import evaluation as ev
from regrasp_mjx.deploy.policy import load_policy


def default_precision_action(w, b, mean, std, clip, obs):
  """mlp_action with the device's default matmul precision (the code before the fix)."""
  x = (obs - mean) / std
  x = jnp.where(clip > 0, jnp.clip(x, -clip, clip), x)
  for wi, bi in zip(w[:-1], b[:-1], strict=True):
    x = jax.nn.relu(x @ wi + bi)
  return jnp.argmax(x @ w[-1] + b[-1], axis=-1).astype(jnp.int32)


def main() -> None:
  p = argparse.ArgumentParser()
  p.add_argument("--n", type=int, default=2_000_000)
  args = p.parse_args()
  rng = np.random.default_rng(0)
  wrist = rng.uniform(-0.88, 0.88, args.n)
  obj = rng.uniform(-135, 135, args.n)
  goal = rng.uniform(-50, 50, args.n)
  vel = np.stack([rng.uniform(-300, 300, args.n), rng.uniform(-1, 1, args.n)], 1)
  obs6 = np.concatenate([np.stack([wrist, obj, goal, np.abs(obj - goal)], 1), vel], 1)
  rows = []
  for path in sorted(glob.glob("policies/*.npz")):
    runtime = load_policy(path)
    obs = obs6[:, : runtime.obs_dim].astype(np.float32)
    want = runtime.act(obs.astype(np.float64))
    pb = ev.stack_policies([ev.load_policy(path)], runtime.obs_dim)
    params = ([w[0] for w in pb.w], [b[0] for b in pb.b], pb.obs_mean[0], pb.obs_std[0])
    rest = (pb.obs_clip[0], jnp.asarray(obs))
    shipped = np.asarray(jax.jit(ev.mlp_action)(*params, *rest))
    default = np.asarray(jax.jit(default_precision_action)(*params, *rest))
    rows.append(
      {
        "policy": path,
        "n": args.n,
        "differ_shipped": int((shipped != want).sum()),
        "differ_default_precision": int((default != want).sum()),
      }
    )
    print(json.dumps(rows[-1]))
  print(f"device: {jax.devices()[0].device_kind}, jax {jax.__version__}")


if __name__ == "__main__":
  main()
