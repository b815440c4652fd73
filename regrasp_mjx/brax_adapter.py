"""A continuous-action face of the environment for Brax's PPO, the peer baseline.

Brax 0.14's PPO has only Gaussian (tanh-squashed) action heads. The adapter takes one scalar in
[-1, 1] and maps it onto the paper's three actions: below -1/3 is action 2 (-0.01 rad), above
+1/3 is action 1 (+0.01 rad), in between holds. ``brax.training.agents.ppo.train`` then trains the
task unchanged. Brax 0.14's ``ppo.train`` calls ``jax.device_put_replicated``, which jax 0.10
removed (google/brax#671); ``install_device_put_replicated`` puts back the replacement the jax
changelog documents (``jax.device_put`` with a ``NamedSharding`` over the devices).
"""

from __future__ import annotations

from regrasp_mjx import mjx_import  # noqa: F401  (first: silences MJX's Warp notice)

# isort: split
import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State, Wrapper

from regrasp_mjx.config import EnvConfig
from regrasp_mjx.env import RegraspEnv


def continuous_to_discrete(a: jax.Array) -> jax.Array:
  """Maps a scalar in [-1, 1] (shape [..., 1]) onto {0: hold, 1: +step, 2: -step}."""
  x = a[..., 0]
  return jnp.where(x > 1.0 / 3.0, 1, jnp.where(x < -1.0 / 3.0, 2, 0)).astype(jnp.int32)


class ContinuousActionWrapper(Wrapper):
  """One continuous action in [-1, 1] in place of the three discrete ones."""

  @property
  def action_size(self) -> int:
    return 1

  def step(self, state: State, action: jax.Array) -> State:
    return self.env.step(state, continuous_to_discrete(action))


def make_brax_env(cfg: EnvConfig | None = None) -> Env:
  """The environment for ``brax.training.agents.ppo.train``.

  Brax's own EpisodeWrapper enforces the time limit (pass ``episode_length``), so the inner
  environment's truncation is pushed out of the way.
  """
  cfg = cfg or EnvConfig()
  import dataclasses

  inner = RegraspEnv(dataclasses.replace(cfg, episode_steps=2**30))
  return ContinuousActionWrapper(inner)


PMAP_AXIS = "i"
"""brax.training.agents.ppo.train's pmap axis name (its _PMAP_AXIS_NAME)."""


def install_device_put_replicated() -> None:
  """Restores ``jax.device_put_replicated`` (removed in jax 0.10) for Brax 0.14's trainers."""
  if hasattr(jax, "device_put_replicated"):
    return

  def device_put_replicated(x, devices):
    devices = list(devices)
    # The mesh axis carries Brax's pmap axis name, so the replicated state has the sharding
    # that ppo.train's pmapped steps return: under another name ("replica", as this shim had),
    # each mix of the two shardings compiled the evaluation and the training step anew (two
    # extra evaluation compiles and one of the training step on the CPU; BENCHMARKS.md, "Brax's
    # recompilations").
    mesh = jax.sharding.Mesh(np.array(devices), (PMAP_AXIS,))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(PMAP_AXIS))

    def put(a):
      a = jnp.asarray(a)
      return jax.device_put(jnp.broadcast_to(a[None], (len(devices), *a.shape)), sharding)

    return jax.tree.map(put, x)

  jax.device_put_replicated = device_put_replicated
