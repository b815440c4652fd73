"""Networks of the paper's Table 2 and the observation normalizer.

Policy: MLP -> 3 logits (categorical over the paper's actions). Value: MLP -> scalar.
Discriminator: MLP on [normalized observation, one-hot action] (4 + 3 = 7 inputs) -> one logit,
D = sigmoid(logit) = P(expert | s, a). ``make_inference_fn(nets) -> make_policy(params) ->
policy(obs, key)`` follows Brax. The normalizer is Brax's running statistics.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from brax.training.acme import running_statistics
from flax import struct

from regrasp_mjx.config import NetConfig

N_ACTIONS = 3


class MLP(nn.Module):
  """Dense layers with ReLU between them; the last layer is linear."""

  hidden: Sequence[int]
  out: int

  @nn.compact
  def __call__(self, x):
    for i, h in enumerate(self.hidden):
      x = nn.relu(nn.Dense(h, name=f"hidden_{i}")(x))
    return nn.Dense(self.out, name="out")(x)


@struct.dataclass
class Networks:
  """The flax modules (static) of one run."""

  policy: MLP = struct.field(pytree_node=False)
  value: MLP = struct.field(pytree_node=False)
  disc: MLP = struct.field(pytree_node=False)
  obs_size: int = struct.field(pytree_node=False)
  obs_clip: float = struct.field(pytree_node=False)


def make_networks(obs_size: int, cfg: NetConfig) -> Networks:
  return Networks(
    policy=MLP(tuple(cfg.policy_hidden), N_ACTIONS),
    value=MLP(tuple(cfg.value_hidden), 1),
    disc=MLP(tuple(cfg.disc_hidden), 1),
    obs_size=obs_size,
    obs_clip=cfg.obs_clip,
  )


def init_normalizer(obs_size: int) -> running_statistics.RunningStatisticsState:
  return running_statistics.init_state(jax.ShapeDtypeStruct((obs_size,), jnp.float32))


def normalize(nets: Networks, norm, obs: jax.Array) -> jax.Array:
  """(obs - mean) / std, clipped to +-obs_clip when obs_clip > 0."""
  return running_statistics.normalize(obs, norm, max_abs_value=nets.obs_clip or None)


def disc_input(obs_n: jax.Array, action: jax.Array) -> jax.Array:
  """[normalized obs, one-hot action]: the discriminator's 7 inputs."""
  return jnp.concatenate([obs_n, jax.nn.one_hot(action, N_ACTIONS)], axis=-1)


def absorbing_input(obs_size: int) -> jax.Array:
  """The absorbing state's discriminator input: a zero action part, which no real pair has."""
  return jnp.zeros((obs_size + N_ACTIONS,))


def make_inference_fn(nets: Networks):
  """``make_policy(params, norm, deterministic) -> policy(obs, key) -> (action, probs)``."""

  def make_policy(policy_params, norm, deterministic: bool = False):
    def policy(obs, key):
      logits = nets.policy.apply(policy_params, normalize(nets, norm, obs))
      action = jnp.where(deterministic, jnp.argmax(logits, -1), jax.random.categorical(key, logits))
      return action.astype(jnp.int32), jax.nn.softmax(logits)

    return policy

  return make_policy
