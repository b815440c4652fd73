"""Shared test setup: CPU only, a persistent compilation cache, and compiled programs reused.

JAX compiles each distinct program once (10-20 s on a 2-core CPU), so environments and jitted
functions are session fixtures, and the cache directory survives between test processes.
"""

import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from regrasp_mjx import cmdline  # noqa: E402

# train.py and eval.py add these flags to XLA_FLAGS, which JAX's cache keys hash: with the same
# flags here their subprocesses and this process share compiled programs.
cmdline.xla_flags()

import jax  # noqa: E402
import pytest  # noqa: E402

CACHE = pathlib.Path(
  os.environ.get("REGRASP_JAX_CACHE", pathlib.Path.home() / ".cache" / "regrasp_mjx" / "jax")
)
cmdline.use_compilation_cache(CACHE)


@pytest.fixture(scope="session")
def cuboid_env():
  from regrasp_mjx.config import EnvConfig
  from regrasp_mjx.env import RegraspEnv

  return RegraspEnv(EnvConfig())


# One batched MJX program serves the physics, randomization and twin tests: each case starts at
# a wrist angle (held there by the servo target) and plays an action sequence.
TRAJ_STEPS = 150
FAR_MM = 1000.0  # goals out of reach: the grip never closes during the holds
TWIN_ACTIONS = [1] * 38 + [0] * 22 + [2] * 20  # tilt, hold (slides), tilt back


def _cases():
  import numpy as np

  cases = {}
  for mu in (0.1, 0.3, 0.5):
    for d, name in ((-0.05, "below"), (0.05, "above")):
      cases[f"hold_{name}_{mu}"] = (np.arctan(mu) + d, mu, 156.0, FAR_MM, [0] * TRAJ_STEPS)
  for mu in (0.1, 0.5):
    for mass in (100.0, 200.0):
      cases[f"vary_{mu}_{mass:.0f}"] = (0.25, mu, mass, FAR_MM, [0] * TRAJ_STEPS)
  twin = TWIN_ACTIONS + [0] * (TRAJ_STEPS - len(TWIN_ACTIONS))
  cases["twin"] = (0.0, 0.3, 156.0, -FAR_MM, twin)
  return cases


@pytest.fixture(scope="session")
def mjx_trajectories(cuboid_env):
  """{case: (object_mm [T], wrist_rad [T])} for the cases of _cases(), one compiled program."""
  import jax.numpy as jnp
  import numpy as np

  env = cuboid_env
  cases = _cases()
  theta, mu, mass, goal, actions = (np.array(v) for v in zip(*cases.values(), strict=True))

  def play(theta, mu, mass, goal, acts, key):
    task = env.reset_task(key, friction=mu, mass_g=mass, goal_mm=goal)
    q = task.data.qpos.at[env.ids.wrist_qpos].set(theta)
    task = task.replace(data=task.data.replace(qpos=q), wrist_target=theta.astype(jnp.float32))

    def body(t, a):
      t, *_ = env.step_task(t, a)
      return t, (env.object_mm(t), env.wrist_rad(t))

    return jax.lax.scan(body, task, acts)[1]

  f = jax.jit(jax.vmap(play, in_axes=(0, 0, 0, 0, 0, None)))
  ys, ws = f(
    jnp.asarray(theta, jnp.float32),
    jnp.asarray(mu, jnp.float32),
    jnp.asarray(mass, jnp.float32),
    jnp.asarray(goal, jnp.float32),
    jnp.asarray(actions, jnp.int32),
    jax.random.PRNGKey(0),
  )
  ys, ws = np.asarray(ys), np.asarray(ws)
  return {k: (ys[i], ws[i]) for i, k in enumerate(cases)}


@pytest.fixture(scope="session")
def vstep(cuboid_env):
  """The vmapped, jitted control step, shared by tests that step a small batch of 4."""
  return jax.jit(jax.vmap(cuboid_env.step_task))


@pytest.fixture(scope="session")
def gail_two_seeds(tmp_path_factory):
  """(run folder, run.train's result, logged lines) of the tiny two-seed GAIL run (3 epochs).

  The suite's shared training run: test_training checks it, test_sharding compares a 4-device
  run with it (computing it while that subprocess compiles), and the BC, resume and episode-limit
  runs reuse its evaluation program through the compilation cache."""
  from configs import tiny

  from regrasp_mjx import run

  out = tmp_path_factory.mktemp("gail")
  logged = []
  res = run.train(tiny("gail", seeds=2, epochs=3), out, progress=False, log=logged.append)
  return out, res, logged
