"""Networks of the paper's Table 2 and the observation normalizer.

Policy: MLP -> 3 logits (categorical over the paper's actions), or with the gaussian head
(``NetConfig.policy_head``) MLP -> (mean, scale) of one Gaussian axis whose sample is binned
into the three actions, as Brax PPO's tanh-Gaussian is; ``policy_logits`` gives the
categorical logits of both heads' greedy policies. Value: MLP -> scalar.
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

from regrasp_mjx.config import GAUSSIAN_BIN, NetConfig

N_ACTIONS = 3
MIN_STD = 0.001
"""The gaussian head's scale is softplus(raw) + MIN_STD, as Brax's NormalTanhDistribution."""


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
  policy_head: str = struct.field(pytree_node=False, default="categorical")


def make_networks(obs_size: int, cfg: NetConfig) -> Networks:
  gaussian = cfg.policy_head == "gaussian"
  return Networks(
    policy=MLP(tuple(cfg.policy_hidden), 2 if gaussian else N_ACTIONS),
    value=MLP(tuple(cfg.value_hidden), 1),
    disc=MLP(tuple(cfg.disc_hidden), 1),
    obs_size=obs_size,
    obs_clip=cfg.obs_clip,
    policy_head=cfg.policy_head,
  )


def gaussian_split(out: jax.Array) -> tuple[jax.Array, jax.Array]:
  """The gaussian head's [..., 2] outputs -> (mean, scale), each [...]."""
  return out[..., 0], jax.nn.softplus(out[..., 1]) + MIN_STD


def gaussian_log_prob(out: jax.Array, x: jax.Array) -> jax.Array:
  """log N(x; mean, scale) of the pre-binning sample x [...].

  Brax's tanh correction is left out: it depends on x alone, so PPO's ratios do not see it.
  """
  mean, std = gaussian_split(out)
  return -0.5 * ((x - mean) / std) ** 2 - jnp.log(std) - 0.5 * jnp.log(2.0 * jnp.pi)


def gaussian_entropy(out: jax.Array, key: jax.Array) -> jax.Array:
  """Brax's entropy estimate of the tanh-squashed Gaussian, [...].

  The Gaussian's entropy plus log |d tanh(x) / dx| at one sample x. The second term falls as the
  sample reaches tanh's flat tails, so the bonus keeps the mean and scale near the bins' edges
  rather than only widening the scale.
  """
  mean, std = gaussian_split(out)
  x = mean + std * jax.random.normal(key, mean.shape)
  log_det = 2.0 * (jnp.log(2.0) - x - jax.nn.softplus(-2.0 * x))
  return 0.5 + 0.5 * jnp.log(2.0 * jnp.pi) + jnp.log(std) + log_det


def gaussian_bin(x: jax.Array) -> jax.Array:
  """A sample (or the mean) -> action: 1 (+step) above GAUSSIAN_BIN, 2 below -GAUSSIAN_BIN, else 0."""
  return jnp.where(x > GAUSSIAN_BIN, 1, jnp.where(x < -GAUSSIAN_BIN, 2, 0)).astype(jnp.int32)


def policy_logits(nets: Networks, policy_params, obs_n: jax.Array) -> jax.Array:
  """Categorical logits [..., 3] of the policy on normalized observations.

  For the gaussian head, (GAUSSIAN_BIN, mean, -mean): their argmax is gaussian_bin(mean), the
  greedy action. They are a linear map of the head's outputs, which export folds into the last
  layer.
  """
  out = nets.policy.apply(policy_params, obs_n)
  if nets.policy_head == "categorical":
    return out
  mean = out[..., 0]
  return jnp.stack([jnp.full_like(mean, GAUSSIAN_BIN), mean, -mean], -1)


def sample_action(nets: Networks, policy_params, obs_n: jax.Array, key: jax.Array):
  """The behaviour policy: (action [...] int32, log_prob [...], latent [...]).

  latent is the gaussian head's pre-binning sample, which its PPO ratio is taken on; for the
  categorical head it is the action as a float.
  """
  out = nets.policy.apply(policy_params, obs_n)
  if nets.policy_head == "categorical":
    action = jax.random.categorical(key, out).astype(jnp.int32)
    log_prob = jnp.take_along_axis(jax.nn.log_softmax(out), action[..., None], -1)[..., 0]
    return action, log_prob, action.astype(jnp.float32)
  mean, std = gaussian_split(out)
  x = mean + std * jax.random.normal(key, mean.shape)
  return gaussian_bin(x), gaussian_log_prob(out, x), x


def log_prob_and_entropy(nets: Networks, policy_params, obs_n, latent, key):
  """(log pi(latent | obs) [...], entropy [...]) for PPO's loss; key draws the gaussian head's
  entropy sample."""
  out = nets.policy.apply(policy_params, obs_n)
  if nets.policy_head == "categorical":
    log_probs_all = jax.nn.log_softmax(out)
    action = latent.astype(jnp.int32)
    log_prob = jnp.take_along_axis(log_probs_all, action[..., None], -1)[..., 0]
    return log_prob, -(jnp.exp(log_probs_all) * log_probs_all).sum(-1)
  return gaussian_log_prob(out, latent), gaussian_entropy(out, key)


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
  """``make_policy(params, norm, deterministic) -> policy(obs, key) -> (action, probs)``.

  probs is the softmax of policy_logits: the categorical head's action probabilities; for the
  gaussian head only a ranking whose argmax is the greedy action.
  """

  def make_policy(policy_params, norm, deterministic: bool = False):
    def policy(obs, key):
      obs_n = normalize(nets, norm, obs)
      logits = policy_logits(nets, policy_params, obs_n)
      sampled, _, _ = sample_action(nets, policy_params, obs_n, key)
      action = jnp.where(deterministic, jnp.argmax(logits, -1), sampled)
      return action.astype(jnp.int32), jax.nn.softmax(logits)

    return policy

  return make_policy
