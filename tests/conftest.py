"""Shared test setup: CPU only, a persistent compilation cache, and compiled programs reused.

JAX compiles each distinct program once (10-20 s on a 2-core CPU), so environments and jitted
functions are session fixtures, and the cache directory survives between test processes.
"""

import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

CACHE = pathlib.Path(
  os.environ.get("REGRASP_JAX_CACHE", pathlib.Path.home() / ".cache" / "regrasp_mjx" / "jax")
)
CACHE.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(scope="session")
def cuboid_env():
  from regrasp_mjx.config import EnvConfig
  from regrasp_mjx.env import RegraspEnv

  return RegraspEnv(EnvConfig())


@pytest.fixture(scope="session")
def jit_step(cuboid_env):
  return jax.jit(cuboid_env.step_task)
