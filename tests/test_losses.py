"""Loss functions against hand-computed values, and GAE against a Python loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from regrasp_mjx import losses, networks


def _gae_reference(r, v, nv, term, done, gamma, lam):
  t_len, b = r.shape
  adv = np.zeros_like(r)
  for j in range(b):
    nxt = 0.0
    for t in reversed(range(t_len)):
      delta = r[t, j] + gamma * nv[t, j] * (1 - term[t, j]) - v[t, j]
      nxt = delta + gamma * lam * (1 - done[t, j]) * nxt
      adv[t, j] = nxt
  return adv


def test_gae_matches_python_loop():
  rng = np.random.default_rng(0)
  shape = (17, 5)
  r, v, nv = (rng.normal(size=shape).astype(np.float32) for _ in range(3))
  done = (rng.uniform(size=shape) < 0.2).astype(np.float32)
  term = done * (rng.uniform(size=shape) < 0.5)  # some ends are truncations
  adv, tgt = losses.gae(
    jnp.array(r), jnp.array(v), jnp.array(nv), jnp.array(term), jnp.array(done), 0.95, 0.9
  )
  ref = _gae_reference(r, v, nv, term, done, 0.95, 0.9)
  np.testing.assert_allclose(np.array(adv), ref, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.array(tgt), ref + v, rtol=1e-5, atol=1e-5)


def test_gae_hand_computed():
  # Two steps, gamma 0.5, lambda 1: delta_1 = 1 + 0.5 * 0 * (1 - 1) - 0 = 1 (terminal);
  # delta_0 = 0 + 0.5 * 2 - 1 = 0; A_0 = 0 + 0.5 * 1 * 1 = 0.5.
  r = jnp.array([[0.0], [1.0]])
  v = jnp.array([[1.0], [0.0]])
  nv = jnp.array([[2.0], [5.0]])
  term = jnp.array([[0.0], [1.0]])
  adv, _ = losses.gae(r, v, nv, term, term, 0.5, 1.0)
  np.testing.assert_allclose(np.array(adv)[:, 0], [0.5, 1.0])


def test_gail_reward_formula():
  # r = -log(1 - D), D = sigmoid(logit). logit 0: D = 0.5, r = log 2 = 0.6931.
  # logit = log 3: D = 0.75, r = -log(0.25) = 1.3863. logit -> -inf: D -> 0, r -> 0.
  r = losses.gail_reward(jnp.array([0.0, np.log(3.0), -30.0]))
  np.testing.assert_allclose(np.array(r), [np.log(2), np.log(4), 0.0], atol=1e-6)
  assert (np.array(losses.gail_reward(jnp.linspace(-5, 5, 11))) >= 0).all()


def test_disc_loss_hand_computed():
  # Expert logit log 3 (D = 0.75): -log 0.75 = 0.28768; policy logit 0 (D = 0.5): -log 0.5.
  loss = losses.disc_loss(jnp.array([np.log(3.0)]), jnp.array([0.0]))
  assert float(loss) == pytest.approx(-np.log(0.75) - np.log(0.5), rel=1e-6)
  # Absorbing shares 0.5 (expert) / 0.25 (policy), policy logit -log 3 (D = 0.25: -log 0.75
  # with label 0) and absorbing logit log 3 on both sides (D = 0.75): the expert's absorbing
  # term has label 1, -log 0.75 = 0.28768, the policy's label 0, -log 0.25 = 1.38629.
  # expert 0.5 * 0.28768 + 0.5 * 0.28768; policy 0.75 * 0.28768 + 0.25 * 1.38629: 0.85002.
  # Flipped absorbing labels, or the two shares swapped, give 1.12473: an error shows.
  log3 = np.log(3.0)
  loss = losses.disc_loss(jnp.array([log3]), jnp.array([-log3]), log3, log3, 0.5, 0.25)
  assert float(loss) == pytest.approx(0.287682 + 0.75 * 0.287682 + 0.25 * 1.386294, rel=1e-5)


def test_bc_loss_hand_computed():
  # Uniform logits over 3 actions: cross-entropy log 3 whatever the label.
  assert float(losses.bc_loss(jnp.zeros((4, 3)), jnp.array([0, 1, 2, 1]))) == pytest.approx(
    np.log(3)
  )
  # logits [log 2, 0, 0] -> p = [0.5, 0.25, 0.25]; labels 0 and 1: (log 2 + log 4) / 2.
  logits = jnp.array([[np.log(2.0), 0, 0]] * 2)
  loss = losses.bc_loss(logits, jnp.array([0, 1]))
  assert float(loss) == pytest.approx((np.log(2) + np.log(4)) / 2, rel=1e-6)


def test_ppo_loss_hand_computed():
  # One sample, uniform policy (log p = -log 3) with old log p = -log 3 + log 2: ratio 0.5.
  # Advantage 1: min(0.5 * 1, clip(0.5, 0.8, 1.2) * 1) = 0.5 -> policy loss -0.5.
  # Value 2 vs target 0: 0.5 * 4 = 2, weighted 0.5 -> 1. Entropy log 3, cost 0.1.
  lp, ent = networks.categorical_log_prob_and_entropy(jnp.zeros((1, 3)), jnp.array([1]))
  loss, aux = losses.ppo_loss(
    lp,
    ent,
    jnp.array([2.0]),
    jnp.array([-np.log(3.0) + np.log(2.0)]),
    jnp.array([1.0]),
    jnp.array([0.0]),
    0.2,
    0.1,
    0.5,
  )
  assert float(aux["policy_loss"]) == pytest.approx(-0.5, rel=1e-6)
  assert float(aux["value_loss"]) == pytest.approx(2.0)
  assert float(aux["entropy"]) == pytest.approx(np.log(3), rel=1e-6)
  assert float(loss) == pytest.approx(-0.5 + 0.5 * 2.0 - 0.1 * np.log(3), rel=1e-6)
  # Negative advantage -1 with ratio 0.5: min(-0.5, clip(0.5) = 0.8 * -1 = -0.8) = -0.8.
  _, aux = losses.ppo_loss(
    lp,
    ent,
    jnp.array([0.0]),
    jnp.array([-np.log(3.0) + np.log(2.0)]),
    jnp.array([-1.0]),
    jnp.array([0.0]),
    0.2,
    0.0,
    0.5,
  )
  assert float(aux["policy_loss"]) == pytest.approx(0.8, rel=1e-6)


def test_bce_is_stable_for_large_logits():
  x = jnp.array([100.0, -100.0])
  out = np.array(losses.bce_with_logits(x, jnp.array([1.0, 0.0])))
  assert np.isfinite(out).all() and (out < 1e-30).all()
  assert jax.grad(lambda z: losses.bce_with_logits(z, 1.0))(jnp.float32(-100.0)) == pytest.approx(
    -1.0
  )


def test_gaussian_head_log_prob_entropy_and_bins():
  from regrasp_mjx.config import GAUSSIAN_BIN

  # mean 0.5, raw scale 0: std = softplus(0) + 0.001 = ln 2 + 0.001 = 0.694147; at x = 1,
  # log N = -0.5 (0.5 / 0.694147)^2 - ln 0.694147 - 0.5 ln(2 pi) = -0.259424 + 0.365084 - 0.918939.
  out = jnp.array([0.5, 0.0])
  np.testing.assert_allclose(networks.gaussian_log_prob(out, jnp.array(1.0)), -0.813289, atol=1e-5)
  # Brax's estimate: the Gaussian's entropy 0.5 + 0.918939 - 0.365084 = 1.053855, plus
  # log |d tanh / dx| = log(1 - tanh(x)^2) at the sample the key draws.
  key = jax.random.PRNGKey(5)
  x = 0.5 + 0.6941472 * jax.random.normal(key, ())
  expected = 1.053855 + np.log(1.0 - np.tanh(float(x)) ** 2)
  np.testing.assert_allclose(networks.gaussian_entropy(out, key), expected, atol=1e-4)
  # Bin edges at atanh(1/3): tanh of the edge is 1/3, the brax_adapter's threshold.
  np.testing.assert_allclose(np.tanh(GAUSSIAN_BIN), 1.0 / 3.0, atol=1e-7)
  xs = jnp.array([-1.0, -GAUSSIAN_BIN - 1e-4, 0.0, GAUSSIAN_BIN + 1e-4, 2.0])
  np.testing.assert_array_equal(networks.gaussian_bin(xs), [2, 2, 0, 1, 1])
