"""The suite's tiny training configuration, shared by in-process tests and subprocesses.

A subprocess that runs one of these configurations under the suite's XLA_FLAGS and cache
(conftest.CACHE) is served the programs an in-process test compiled, or compiles them for it.
"""

from regrasp_mjx.config import EnvConfig, PPOConfig, TrainConfig


def tiny(algo, **kw):
  base = dict(
    algo=algo,
    env=EnvConfig(episode_steps=100),
    num_envs=32,
    unroll_length=8,
    updates_per_epoch=16,
    checkpoint_every_s=0.0,
    epochs=2,
    eval_envs=20,
    ppo=PPOConfig(num_minibatches=2, update_epochs=2),
  )
  return TrainConfig.cpu(**{**base, **kw})
