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

from regrasp_mjx import mjx_import  # noqa: F401  (first: silences MJX's Warp notice)

# isort: split
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from brax.training.acme import running_statistics
from flax import struct

from regrasp_mjx.config import GAUSSIAN_BIN, NetConfig

N_ACTIONS = 3
MIN_STD = 0.001
"""The gaussian head's scale is softplus(raw) + MIN_STD, as Brax's NormalTanhDistribution."""
GAUSSIAN_TO_LOGITS = (
  np.array([[0.0, 1.0, -1.0], [0.0, 0.0, 0.0]], np.float32),
  np.array([GAUSSIAN_BIN, 0.0, 0.0], np.float32),
)
"""(W [2, 3], b [3]): the gaussian head's outputs (mean, raw scale) -> the logits
(GAUSSIAN_BIN, mean, -mean), whose argmax is gaussian_bin(mean), the greedy action. export
folds the map into the last layer."""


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


def categorical_log_prob_and_entropy(logits: jax.Array, actions: jax.Array):
  """(log p(actions) [...], entropy [...]) of the categorical head's logits [..., 3]."""
  log_probs_all = jax.nn.log_softmax(logits)
  log_prob = jnp.take_along_axis(log_probs_all, actions[..., None], -1)[..., 0]
  return log_prob, -(jnp.exp(log_probs_all) * log_probs_all).sum(-1)


def gaussian_split(out: jax.Array) -> tuple[jax.Array, jax.Array]:
  """The gaussian head's [..., 2] outputs -> (mean, scale), each [...]."""
  return out[..., 0], jax.nn.softplus(out[..., 1]) + MIN_STD


def gaussian_sample(out: jax.Array, key: jax.Array) -> jax.Array:
  """One pre-binning sample x ~ N(mean, scale) [...]."""
  mean, std = gaussian_split(out)
  return mean + std * jax.random.normal(key, mean.shape)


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
  x = gaussian_sample(out, key)
  log_det = 2.0 * (jnp.log(2.0) - x - jax.nn.softplus(-2.0 * x))
  return 0.5 + 0.5 * jnp.log(2.0 * jnp.pi) + jnp.log(gaussian_split(out)[1]) + log_det


def gaussian_bin(x: jax.Array) -> jax.Array:
  """A sample (or the mean) -> action: 1 (+step) above GAUSSIAN_BIN, 2 below -GAUSSIAN_BIN, else 0."""
  return jnp.where(x > GAUSSIAN_BIN, 1, jnp.where(x < -GAUSSIAN_BIN, 2, 0)).astype(jnp.int32)


def _logits(nets: Networks, out: jax.Array) -> jax.Array:
  if nets.policy_head == "categorical":
    return out
  w, b = GAUSSIAN_TO_LOGITS
  return out @ w + b


def _sample(nets: Networks, out: jax.Array, key: jax.Array):
  if nets.policy_head == "categorical":
    action = jax.random.categorical(key, out).astype(jnp.int32)
    return action, categorical_log_prob_and_entropy(out, action)[0], None
  x = gaussian_sample(out, key)
  return gaussian_bin(x), gaussian_log_prob(out, x), x


def policy_logits(nets: Networks, policy_params, obs_n: jax.Array) -> jax.Array:
  """Categorical logits [..., 3] of the policy on normalized observations; for the gaussian head
  GAUSSIAN_TO_LOGITS of its outputs, whose argmax is its greedy action."""
  return _logits(nets, nets.policy.apply(policy_params, obs_n))


def sample_action(nets: Networks, policy_params, obs_n: jax.Array, key: jax.Array):
  """The behaviour policy: (action [...] int32, log_prob [...], latent [...] or None).

  latent is the gaussian head's pre-binning sample, which its PPO ratio is taken on; None for
  the categorical head, whose ratio is taken on the action.
  """
  return _sample(nets, nets.policy.apply(policy_params, obs_n), key)


def log_prob_and_entropy(nets: Networks, policy_params, obs_n, taken, key):
  """(log pi(taken | obs) [...], entropy [...]) for PPO's loss; taken is the action for the
  categorical head, the latent for the gaussian one, and key draws the latter's entropy sample."""
  out = nets.policy.apply(policy_params, obs_n)
  if nets.policy_head == "categorical":
    return categorical_log_prob_and_entropy(out, taken)
  return gaussian_log_prob(out, taken), gaussian_entropy(out, key)


def init_normalizer(obs_size: int) -> running_statistics.RunningStatisticsState:
  return running_statistics.init_state(jax.ShapeDtypeStruct((obs_size,), jnp.float32))


def update_normalizer(norm, obs: jax.Array, floor: jax.Array | None = None):
  """The running statistics updated with ``obs`` [..., obs_size]; with ``floor`` [obs_size]
  (NetConfig.obs_std_floor) their std is at least it. Each update recomputes the std from the
  summed variance, so the floor bounds what normalizes without biasing what is tracked."""
  norm = running_statistics.update(norm, obs)
  return norm if floor is None else norm.replace(std=jnp.maximum(norm.std, floor))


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
      out = nets.policy.apply(policy_params, normalize(nets, norm, obs))
      logits = _logits(nets, out)
      action = jnp.argmax(logits, -1) if deterministic else _sample(nets, out, key)[0]
      return action.astype(jnp.int32), jax.nn.softmax(logits)

    return policy

  return make_policy
