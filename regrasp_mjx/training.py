"""The compiled training loop of PPO, GAIL and BC on the batched environment.

``make_trainer(cfg)`` builds pure functions: ``init(key) -> TrainState`` and
``epoch(state) -> (state, metrics)``, where an epoch is ``updates_per_epoch`` updates under one
``lax.scan``; each PPO/GAIL update rolls out ``unroll_length`` steps of ``num_envs``
environments (auto-reset with fresh goals, frictions and masses), trains the discriminator
(GAIL), computes GAE and runs minibatched PPO epochs. BC runs ``steps_per_epoch`` SGD steps.
Both functions are traceable, so ``vmap`` over a leading seed axis trains several seeds in one
program, and the environment axis can be sharded over local devices (``shard_batch``).
``evaluate(state, key)`` runs greedy random-goal trials. The host loop lives in ``run.py``.
"""

from __future__ import annotations

from regrasp_mjx import mjx_import  # noqa: F401  (first: silences MJX's Warp notice)

# isort: split
import dataclasses
import functools
import hashlib
import pathlib
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.base import State
from brax.training.acme import running_statistics
from flax import struct

from regrasp_mjx import cmdline, losses
from regrasp_mjx import demos as demos_lib
from regrasp_mjx import networks as nets_lib
from regrasp_mjx.config import TrainConfig
from regrasp_mjx.env import RegraspEnv


@struct.dataclass
class TrainState:
  """Everything a run carries between epochs; a checkpoint holds exactly this."""

  policy_params: Any
  value_params: Any
  opt_state: Any
  disc_params: Any
  disc_opt_state: Any
  normalizer: running_statistics.RunningStatisticsState
  env_state: State
  """The batched environment state, [num_envs, ...]."""
  key: jax.Array
  env_steps: jax.Array
  """Environment steps taken so far (per seed), float32 to avoid int32 overflow (2.1e9 steps:
  under two hours of the gpu preset on an H100). Exact while below 2^24 times the largest power
  of two that divides ``batch_size`` (every preset's is a power of two: 3.4e10 steps for the cpu
  preset, 2.2e12 for the gpu preset); past that an update may round it by half a float32
  spacing."""
  updates: jax.Array
  episodes: jax.Array
  """Training episodes completed so far, float32: exact to 2^24 (16.8 million) episodes, then
  within a relative 6e-8 per update (``max_episodes`` stops are checked against it)."""


class Transition(NamedTuple):
  """One control step of the batch, time-major [T, B, ...] once stacked."""

  obs: jax.Array
  action: jax.Array
  latent: jax.Array | None
  """The gaussian head's pre-binning sample, which the behaviour log-probability is of; None for
  the categorical head, whose log-probability is of the action."""
  log_prob: jax.Array
  reward: jax.Array
  done: jax.Array
  terminal: jax.Array
  next_obs: jax.Array
  success: jax.Array
  dropped: jax.Array
  nonfinite: jax.Array


@dataclasses.dataclass(frozen=True)
class Trainer:
  """The pure functions of one configuration."""

  cfg: TrainConfig
  env: RegraspEnv
  nets: nets_lib.Networks
  init: Any
  epoch: Any
  evaluate: Any
  rollout: Any
  """``rollout(state, key) -> (env_state, transitions)``: one update's ``unroll_length`` steps
  of the batch under the current policy (what an update collects; benchmarks time it alone)."""
  demos: DemosSource | None = None
  """GAIL's and BC's demonstrations: where they came from (``None`` for PPO)."""


@dataclasses.dataclass(frozen=True)
class DemosSource:
  """A demonstrations file as training read it."""

  path: str
  sha256: str
  episodes: int
  terminated: int
  """Episodes that end in a terminal state (``demos.Demos.terminated``): GAIL's absorbing
  transitions on the expert side, as ``Transition.terminal`` on the policy's."""
  env_differences: tuple[str, ...]
  """``demos.env_differences`` against the training environment: empty when they match."""

  def to_dict(self) -> dict:
    path = demos_lib.recorded_path(self.path)
    return {"path": path, "sha256": self.sha256, "episodes": self.episodes}


def _expert_arrays(cfg: TrainConfig, obs_size: int):
  """Demonstration pairs for GAIL/BC, validated against the environment's observation."""
  path = cfg.demos or str(demos_lib.DEFAULT_DEMOS)
  d = demos_lib.load(path)
  if d.obs_dim != obs_size:
    raise ValueError(
      f"demonstrations {path} have {d.obs_dim}-D observations but the environment's are "
      f"{obs_size}-D (obs_velocities={obs_size == 6})"
    )
  source = DemosSource(
    path=str(path),
    sha256=hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest(),
    episodes=d.n_episodes,
    terminated=int(d.terminated().sum()),
    env_differences=tuple(demos_lib.env_differences(d, cfg.env)),
  )
  return jnp.asarray(d.obs), jnp.asarray(d.actions), source


def make_trainer(cfg: TrainConfig) -> Trainer:
  """Builds the environment, networks, optimizers and the pure init/epoch/evaluate functions."""
  env = RegraspEnv(cfg.env)
  obs_size = env.observation_size
  nets = nets_lib.make_networks(obs_size, cfg.net)
  pcfg, gcfg = cfg.ppo, cfg.gail
  use_demos = cfg.algo in ("gail", "bc")
  demos_source = None
  if use_demos:
    expert_obs, expert_act, demos_source = _expert_arrays(cfg, obs_size)
    n_expert = expert_obs.shape[0]
    expert_abs_frac = demos_source.terminated / (n_expert + demos_source.terminated)
  lr = cfg.bc.learning_rate if cfg.algo == "bc" else pcfg.learning_rate
  optimizer = optax.chain(optax.clip_by_global_norm(pcfg.max_grad_norm), optax.adam(lr))
  disc_optimizer = optax.adam(gcfg.learning_rate)
  std_floor = jnp.asarray(cfg.env.obs_resolution, jnp.float32) if cfg.net.obs_std_floor else None
  update_normalizer = functools.partial(nets_lib.update_normalizer, floor=std_floor)

  def env_reset(key):
    return env.reset(key)

  # ----------------------------------------------------------------------------------------- init
  def init(key) -> TrainState:
    k_pol, k_val, k_disc, k_env, key = jax.random.split(key, 5)
    dummy = jnp.zeros((obs_size,))
    policy_params = nets.policy.init(k_pol, dummy)
    value_params = nets.value.init(k_val, dummy)
    disc_params = nets.disc.init(k_disc, nets_lib.disc_input(dummy, jnp.int32(0)))
    normalizer = nets_lib.init_normalizer(obs_size)
    if use_demos:
      # The normalizer starts from the demonstrations, so that D and the first rollouts see the
      # same scale; it then tracks the policy's own observations (not for BC, which never acts).
      normalizer = update_normalizer(normalizer, expert_obs)
    env_state = jax.vmap(env_reset)(jax.random.split(k_env, cfg.num_envs))
    zero = jnp.zeros(())
    return TrainState(
      policy_params=policy_params,
      value_params=value_params,
      opt_state=optimizer.init((policy_params, value_params)),
      disc_params=disc_params,
      disc_opt_state=disc_optimizer.init(disc_params),
      normalizer=normalizer,
      env_state=env_state,
      key=key,
      env_steps=zero,
      updates=zero,
      episodes=zero,
    )

  # -------------------------------------------------------------------------------------- rollout
  def rollout(ts: TrainState, key):
    def step(carry, k):
      env_state = carry
      k_act, k_reset = jax.random.split(k)
      obs = env_state.obs
      # Named scopes label the device time of each part for bench/profile_epoch.py.
      with jax.named_scope("policy"):
        obs_n = nets_lib.normalize(nets, ts.normalizer, obs)
        action, log_prob, latent = nets_lib.sample_action(nets, ts.policy_params, obs_n, k_act)
      with jax.named_scope("env"):
        new_state, stepped = jax.vmap(env.step_autoreset)(
          env_state, action, jax.random.split(k_reset, cfg.num_envs)
        )
      trunc = stepped.info["truncation"]
      done = stepped.done
      tr = Transition(
        obs=obs,
        action=action,
        latent=latent,
        log_prob=log_prob,
        reward=stepped.reward,
        done=done,
        terminal=done * (1.0 - trunc),
        next_obs=stepped.obs,
        success=stepped.metrics["success"],
        dropped=stepped.metrics["dropped"],
        nonfinite=stepped.metrics["nonfinite"],
      )
      return new_state, tr

    env_state, traj = jax.lax.scan(step, ts.env_state, jax.random.split(key, cfg.unroll_length))
    return env_state, traj

  # ------------------------------------------------------------------------------- discriminator
  def disc_logits(disc_params, norm, obs, action):
    x = nets_lib.disc_input(nets_lib.normalize(nets, norm, obs), action)
    return nets.disc.apply(disc_params, x)[..., 0]

  abs_in = nets_lib.absorbing_input(obs_size)

  def disc_update(ts: TrainState, traj: Transition):
    obs = traj.obs.reshape(-1, obs_size)
    act = traj.action.reshape(-1)
    n_term = traj.terminal.sum()
    policy_abs_frac = n_term / (obs.shape[0] + n_term)

    def loss_fn(dp):
      e_logit = disc_logits(dp, ts.normalizer, expert_obs, expert_act)
      p_logit = disc_logits(dp, ts.normalizer, obs, act)
      if gcfg.absorbing:
        a_logit = nets.disc.apply(dp, abs_in)[0]
        loss = losses.disc_loss(
          e_logit, p_logit, a_logit, a_logit, expert_abs_frac, policy_abs_frac
        )
      else:
        loss = losses.disc_loss(e_logit, p_logit)
      if gcfg.grad_penalty > 0:
        x_e = nets_lib.disc_input(nets_lib.normalize(nets, ts.normalizer, expert_obs), expert_act)
        g = jax.vmap(jax.grad(lambda x: nets.disc.apply(dp, x)[0]))(x_e)
        loss = loss + gcfg.grad_penalty * (g**2).sum(-1).mean()
      return loss, (jax.nn.sigmoid(e_logit).mean(), jax.nn.sigmoid(p_logit).mean())

    def one(carry, _):
      dp, opt = carry
      (loss, (d_e, d_p)), grads = jax.value_and_grad(loss_fn, has_aux=True)(dp)
      updates, opt = disc_optimizer.update(grads, opt, dp)
      return (optax.apply_updates(dp, updates), opt), (loss, d_e, d_p, optax.tree.norm(grads))

    (dp, opt), (loss, d_e, d_p, gnorm) = jax.lax.scan(
      one, (ts.disc_params, ts.disc_opt_state), None, length=gcfg.disc_updates
    )
    metrics = {
      "disc/loss": loss[-1],
      "disc/d_expert": d_e[-1],
      "disc/d_policy": d_p[-1],
      "disc/grad_norm": gnorm[-1],
    }
    return ts.replace(disc_params=dp, disc_opt_state=opt), metrics

  # --------------------------------------------------------------------------------- PPO update
  def value_fn(vp, norm, obs):
    return nets.value.apply(vp, nets_lib.normalize(nets, norm, obs))[..., 0]

  def ppo_update(ts: TrainState, traj: Transition, key):
    env_r = traj.reward * pcfg.reward_scale
    values = value_fn(ts.value_params, ts.normalizer, traj.obs)
    next_values = value_fn(ts.value_params, ts.normalizer, traj.next_obs)
    terminal = traj.terminal
    metrics = {}
    if cfg.algo == "gail":
      with jax.named_scope("discriminator"):
        d_logit = disc_logits(ts.disc_params, ts.normalizer, traj.obs, traj.action)
      g_r = losses.gail_reward(d_logit)
      rewards = g_r + gcfg.env_reward_weight * env_r
      metrics["reward/gail"] = g_r.mean()
      if gcfg.absorbing:
        # Absorbing state: after a termination the agent would collect -log(1 - D(s_abs))
        # forever, so terminals bootstrap from r_abs / (1 - gamma) instead of zero.
        r_abs = losses.gail_reward(nets.disc.apply(ts.disc_params, abs_in)[0])
        v_abs = r_abs / (1.0 - pcfg.discount)
        next_values = jnp.where(terminal > 0, v_abs, next_values)
        terminal = jnp.zeros_like(terminal)
        metrics["reward/absorbing"] = r_abs
    else:
      rewards = env_r
    adv, targets = losses.gae(
      rewards, values, next_values, terminal, traj.done, pcfg.discount, pcfg.gae_lambda
    )
    n = cfg.batch_size
    flat = lambda x: x.reshape((n, *x.shape[2:]))  # noqa: E731
    taken = traj.action if traj.latent is None else traj.latent
    data = (flat(traj.obs), flat(taken), flat(traj.log_prob), flat(adv), flat(targets))

    def loss_fn(params, batch, k_ent):
      pp, vp = params
      obs, taken, old_lp, a, tgt = batch
      if pcfg.normalize_advantage:
        a = (a - a.mean()) / (a.std() + 1e-8)
      obs_n = nets_lib.normalize(nets, ts.normalizer, obs)
      log_prob, entropy = nets_lib.log_prob_and_entropy(nets, pp, obs_n, taken, k_ent)
      v = nets.value.apply(vp, obs_n)[..., 0]
      return losses.ppo_loss(
        log_prob, entropy, v, old_lp, a, tgt, pcfg.clip_eps, pcfg.entropy_cost, pcfg.value_cost
      )

    def minibatch(carry, x):
      params, opt = carry
      batch, k_ent = x
      (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, k_ent)
      updates, opt = optimizer.update(grads, opt, params)
      aux = {**aux, "loss": loss, "grad_norm": optax.tree.norm(grads)}
      return (optax.apply_updates(params, updates), opt), aux

    def epoch_pass(carry, k):
      perm = jax.random.permutation(k, n)
      mb = jax.tree.map(lambda x: x[perm].reshape((pcfg.num_minibatches, -1, *x.shape[1:])), data)
      # The gaussian head's entropy samples, one key per minibatch; folded off k, so that the
      # categorical head's permutations are the ones they were before the head existed. Not
      # fold_in(k, 1): that is split(k)[1], the key permutation's shuffle draws its sort keys
      # from (its first round).
      k_ent = jax.random.split(jax.random.fold_in(k, 2), pcfg.num_minibatches)
      return jax.lax.scan(minibatch, carry, (mb, k_ent))

    (params, opt), aux = jax.lax.scan(
      epoch_pass,
      ((ts.policy_params, ts.value_params), ts.opt_state),
      jax.random.split(key, pcfg.update_epochs),
    )
    aux = jax.tree.map(lambda x: x[-1, -1], aux)
    metrics.update({f"ppo/{k}": v for k, v in aux.items()})
    metrics["reward/env"] = traj.reward.mean()
    return ts.replace(policy_params=params[0], value_params=params[1], opt_state=opt), metrics

  def rl_update(ts: TrainState, _):
    key, k_roll, k_ppo = jax.random.split(ts.key, 3)
    env_state, traj = rollout(ts, k_roll)
    ts = ts.replace(env_state=env_state, key=key)
    metrics = {}
    if cfg.algo == "gail":
      with jax.named_scope("discriminator"):
        ts, metrics = disc_update(ts, traj)
    with jax.named_scope("learning"):
      ts, m = ppo_update(ts, traj, k_ppo)
      metrics.update(m)
      # The normalizer follows the policy's observations after the update, so the ratios of
      # this update were computed under the normalizer the rollout used.
      ts = ts.replace(normalizer=update_normalizer(ts.normalizer, traj.obs))
    ended = traj.done.sum()
    metrics.update(
      {
        "train/episodes": ended,
        "train/successes": traj.success.sum(),
        "train/drops": traj.dropped.sum(),
        "train/nonfinite": traj.nonfinite.sum(),
      }
    )
    ts = ts.replace(
      env_steps=ts.env_steps + cfg.batch_size,
      updates=ts.updates + 1,
      episodes=ts.episodes + ended,
    )
    return ts, metrics

  # ----------------------------------------------------------------------------------------- BC
  def bc_update(ts: TrainState, _):
    key, k = jax.random.split(ts.key)
    idx = jax.random.randint(k, (cfg.bc.batch_size,), 0, n_expert)

    def loss_fn(params):
      pp, _ = params
      logits = nets.policy.apply(pp, nets_lib.normalize(nets, ts.normalizer, expert_obs[idx]))
      return losses.bc_loss(logits, expert_act[idx])

    params = (ts.policy_params, ts.value_params)
    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt = optimizer.update(grads, ts.opt_state, params)
    params = optax.apply_updates(params, updates)
    ts = ts.replace(
      policy_params=params[0],
      value_params=params[1],
      opt_state=opt,
      key=key,
      updates=ts.updates + 1,
    )
    return ts, {"bc/loss": loss, "bc/grad_norm": optax.tree.norm(grads)}

  # -------------------------------------------------------------------------------------- epoch
  def epoch(ts: TrainState):
    if cfg.algo == "bc":
      ts, m = jax.lax.scan(bc_update, ts, None, length=cfg.bc.steps_per_epoch)
    else:
      ts, m = jax.lax.scan(rl_update, ts, None, length=cfg.updates_per_epoch)
    sums = {k: v.sum() for k, v in m.items() if k.startswith("train/")}
    means = {k: v.mean() for k, v in m.items() if not k.startswith("train/")}
    if sums:
      ended = jnp.maximum(sums["train/episodes"], 1)
      sums["train/success_rate"] = sums["train/successes"] / ended
      sums["train/drop_rate"] = sums["train/drops"] / ended
    return ts, {**sums, **means, "env_steps": ts.env_steps, "episodes": ts.episodes}

  # ----------------------------------------------------------------------------------- evaluate
  horizon = cfg.env.episode_steps

  def evaluate(ts: TrainState, key):
    """Greedy policy on eval_envs random-goal trials; each trial ends at its first done.

    A while loop over the whole batch stops as soon as every trial has ended, so a good policy
    is evaluated in about its episode length rather than the full horizon. ``eval/nonfinite`` is
    the share of trials that ended non-finite; ``eval/final_error_mm`` averages the others
    (NaN when none is left).
    """
    policy = lambda obs: jnp.argmax(  # noqa: E731
      nets_lib.policy_logits(nets, ts.policy_params, nets_lib.normalize(nets, ts.normalizer, obs)),
      -1,
    ).astype(jnp.int32)
    # The training environment: evaluation sees its observation noise and delay too.
    state = jax.vmap(env.reset)(jax.random.split(key, cfg.eval_envs))
    z = jnp.zeros((cfg.eval_envs,))
    carry = (state, jnp.zeros((cfg.eval_envs,), bool), z, z, z, z, jnp.int32(0))

    def cond(c):
      return (c[-1] < horizon) & ~c[1].all()

    def body(c):
      s, done, win, drop, bad, dist, t = c
      s2 = jax.vmap(env.step)(s, policy(s.obs))
      first = (~done) & (s2.done > 0)
      win = jnp.where(first, s2.metrics["success"], win)
      drop = jnp.where(first, s2.metrics["dropped"], drop)
      bad = jnp.where(first, s2.metrics["nonfinite"], bad)
      dist = jnp.where(done, dist, s2.metrics["distance_mm"])
      keep = lambda a, b: jnp.where(  # noqa: E731
        done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b
      )
      s2 = jax.tree.map(keep, s, s2)
      return (s2, done | (s2.done > 0), win, drop, bad, dist, t + 1)

    _, _, win, drop, bad, dist, _ = jax.lax.while_loop(cond, body, carry)
    finite = 1.0 - bad  # a non-finite trial has no final distance (its step reports 0 mm)
    return {
      "eval/success": win.mean(),
      "eval/drop": drop.mean(),
      "eval/nonfinite": bad.mean(),
      "eval/final_error_mm": (dist * finite).sum() / finite.sum(),  # NaN if none is finite
    }

  return Trainer(
    cfg=cfg,
    env=env,
    nets=nets,
    init=init,
    epoch=epoch,
    evaluate=evaluate,
    rollout=rollout,
    demos=demos_source,
  )


def over_seeds(fn: Callable, seeds: int, batch: int | None = None) -> Callable:
  """``fn`` over a leading seed axis of every argument and result, in the form that ran fastest.

  Several seeds: ``jax.vmap``. One seed on a GPU: the axis is indexed away and put back, the
  same computation without vmap's batching pass, which for the physics' nested while loops
  costs more than tracing them (2-core CPU, gpu preset's PPO: tracing the evaluation 6.7 ->
  2.4 s); on the H100 the compiled forms run within 1.6% of each other but for the evaluation,
  vmapped 6% faster, and the lowering is on the way to the first log. On the CPU the compiled
  forms differ: under ``cmdline.CPU_FLAGS`` (which train.py, eval.py and the tests set) the
  vmapped physics ran 1.16-1.48x faster than the indexed one at 64-1,024 environments, so one
  seed's physics stays under vmap there; under XLA's default YNNPACK reductions the vmapped one
  ran 1.8-2.5x slower from 128 environments on, so without the flags only programs of 64 or
  fewer environments stay under vmap (BENCHMARKS.md "Compiling: the seed axis" and "The CPU's
  YNNPACK reductions"). ``batch`` None: indexed (programs without a batch of physics).
  """
  cpu = batch is not None and jax.default_backend() == "cpu"
  if seeds > 1 or (cpu and (batch <= 64 or cmdline.cpu_flags_set())):
    return jax.vmap(fn)

  def one(*args):
    out = fn(*jax.tree.map(lambda x: x[0], args))
    return jax.tree.map(lambda x: jnp.asarray(x)[None], out)

  one.__name__ = one.__qualname__ = getattr(fn, "__name__", "one")  # jit(epoch) in logs
  return one


def jit_init(trainer: Trainer):
  """``trainer.init`` over its seeds, jitted: ``jit_init(t)(seed_keys(t.cfg))`` is a fresh
  [seeds, ...] state and ``jit_init(t).eval_shape(seed_keys(t.cfg))`` its shapes."""
  return jax.jit(over_seeds(trainer.init, trainer.cfg.seeds))


def seed_keys(cfg: TrainConfig) -> jax.Array:
  """One PRNG key per seed: seed, seed + 1, ... ([seeds, 2])."""
  return jnp.stack([jax.random.PRNGKey(cfg.seed + i) for i in range(cfg.seeds)])


def batch_shardings(ts: TrainState) -> TrainState:
  """Where ``shard_batch`` places each leaf of a [seeds, envs, ...] state (arrays or shapes).

  With one device, on it; otherwise the environment axis of ``env_state`` across the local
  devices and everything else replicated.
  """
  devices = jax.local_devices()
  if len(devices) == 1:
    one = jax.sharding.SingleDeviceSharding(devices[0])
    return jax.tree.map(lambda _: one, ts)
  mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
  rep = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
  env_sh = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(None, "batch"))
  env_state = jax.tree.map(lambda x: env_sh if x.ndim >= 2 else rep, ts.env_state)
  rest = jax.tree.map(lambda _: rep, ts.replace(env_state=None))
  return rest.replace(env_state=env_state)


def shard_batch(ts: TrainState) -> TrainState:
  """Places a [seeds, envs, ...] state as ``batch_shardings`` says.

  Parameters and optimizer states are replicated; XLA then inserts the all-reduce of the
  batch means. With one device the state goes on it, as a fresh state is: a state loaded from a
  checkpoint (numpy) would otherwise key another compilation of the same programs.
  """
  return jax.device_put(ts, batch_shardings(ts))
