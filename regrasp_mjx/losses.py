"""Pure loss functions of PPO, GAIL and BC, and GAE. Hand-computed values in tests/test_losses.py.

Sign conventions: the discriminator's D(s, a) = sigmoid(logit) is the probability that (s, a)
came from the expert. It is trained by binary cross-entropy with expert label 1 and policy
label 0, and the policy is rewarded by r = -log(1 - D(s, a)) = softplus(logit) >= 0, the GAIL
reward of Ho & Ermon; the paper's loss (its Eq. 4) is the same with D's meaning flipped.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def gae(rewards, values, next_values, terminal, done, discount, lam):
  """Generalized advantage estimation over time-major [T, B] arrays.

  delta_t = r_t + gamma * next_value_t * (1 - terminal_t) - V_t; the recursion
  A_t = delta_t + gamma * lambda * (1 - done_t) * A_{t+1} stops at every episode end (done
  includes truncation, whose next_value is the value of the pre-reset next observation).
  Returns (advantages, value targets), both [T, B].
  """
  deltas = rewards + discount * next_values * (1.0 - terminal) - values

  def body(adv_next, x):
    delta, d = x
    adv = delta + discount * lam * (1.0 - d) * adv_next
    return adv, adv

  _, adv = jax.lax.scan(body, jnp.zeros_like(rewards[0]), (deltas, done), reverse=True)
  return adv, adv + values


def ppo_loss(
  log_probs, entropy, values, old_log_probs, advantages, targets, clip_eps, entropy_cost, value_cost
):
  """Clipped surrogate + value MSE - entropy bonus; (loss, aux dict).

  log_probs are the taken actions' log-probabilities under the current policy and entropy the
  per-sample entropies, from either policy head (networks.log_prob_and_entropy).
  """
  ratio = jnp.exp(log_probs - old_log_probs)
  surrogate = jnp.minimum(
    ratio * advantages, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
  )
  policy_loss = -surrogate.mean()
  value_loss = 0.5 * ((values - targets) ** 2).mean()
  entropy = entropy.mean()
  loss = policy_loss + value_cost * value_loss - entropy_cost * entropy
  approx_kl = ((ratio - 1.0) - (log_probs - old_log_probs)).mean()
  return loss, {
    "policy_loss": policy_loss,
    "value_loss": value_loss,
    "entropy": entropy,
    "approx_kl": approx_kl,
  }


def gail_reward(logits):
  """r = -log(1 - D) with D = sigmoid(logit); equal to softplus(logit)."""
  return jax.nn.softplus(logits)


def bce_with_logits(logits, labels):
  """Binary cross-entropy of sigmoid(logits) against labels in {0, 1}, elementwise."""
  return jnp.maximum(logits, 0) - logits * labels + jnp.log1p(jnp.exp(-jnp.abs(logits)))


def disc_loss(
  expert_logits,
  policy_logits,
  expert_abs_logit=None,
  policy_abs_logit=None,
  expert_abs_frac=0.0,
  policy_abs_frac=0.0,
):
  """BCE with expert label 1 and policy label 0, each side a mixture with its absorbing state.

  expert_abs_frac (policy_abs_frac) is the share of absorbing samples on that side: the number
  of episode ends over pairs plus ends, as if absorbing transitions were added to the batch.
  """
  e = bce_with_logits(expert_logits, 1.0).mean()
  p = bce_with_logits(policy_logits, 0.0).mean()
  if expert_abs_logit is not None:
    e = (1.0 - expert_abs_frac) * e + expert_abs_frac * bce_with_logits(expert_abs_logit, 1.0)
    p = (1.0 - policy_abs_frac) * p + policy_abs_frac * bce_with_logits(policy_abs_logit, 0.0)
  return e + p


def bc_loss(logits, actions):
  """Mean cross-entropy of the categorical policy on the demonstrated actions."""
  log_probs = jax.nn.log_softmax(logits)
  return -jnp.take_along_axis(log_probs, actions[..., None], -1)[..., 0].mean()
