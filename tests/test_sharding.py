"""The environment batch sharded over 4 (host CPU) devices trains like one device.

Each run is a subprocess because the device count is fixed when jax starts
(XLA_FLAGS=--xla_force_host_platform_device_count=4). Same config, same seed, same total batch:
metrics agree within float tolerance (the batch means are reduced across devices in another
order).
"""

import json
import os
import subprocess
import sys

import pytest
from conftest import CACHE

SCRIPT = """
import json, pathlib, sys, jax
from regrasp_mjx import cmdline, run
# The suite's persistent cache (conftest.CACHE): the two processes' programs are compiled once
# per machine, not at every run of the suite (164 s of a warm 9-minute suite without it).
cmdline.use_compilation_cache(pathlib.Path(sys.argv[2]))
from regrasp_mjx.config import EnvConfig, PPOConfig, TrainConfig
cfg = TrainConfig.cpu(algo="gail", env=EnvConfig(episode_steps=60), num_envs=16, unroll_length=8,
                      updates_per_epoch=4, epochs=1, eval_envs=8,
                      ppo=PPOConfig(num_minibatches=2, update_epochs=1))
res = run.train(cfg, sys.argv[1], progress=False, log=lambda *_: None)
import csv
rows = list(csv.DictReader(open(sys.argv[1] + "/metrics.csv")))
print(json.dumps({"devices": len(jax.devices()), "row": rows[-1]}))
"""


def _start(tmp_path, n_devices):
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={n_devices}"
  out = tmp_path / f"run{n_devices}"
  return subprocess.Popen(
    [sys.executable, "-c", SCRIPT, str(out), str(CACHE)],
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
    env=env,
  )


def _result(proc):
  out, err = proc.communicate(timeout=900)
  assert proc.returncode == 0, err[-2000:]
  return json.loads(out.strip().splitlines()[-1])


def test_four_devices_match_one(tmp_path):
  # Both runs at once: each is mostly compilation, which a second core speeds up.
  procs = [_start(tmp_path, 1), _start(tmp_path, 4)]
  one, four = (_result(p) for p in procs)
  assert one["devices"] == 1 and four["devices"] == 4
  for k in ("env_steps", "episodes", "train/success_rate", "eval/success"):
    assert float(one["row"][k]) == pytest.approx(float(four["row"][k]), abs=1e-6), k
  for k in ("disc/d_policy", "ppo/loss", "reward/env"):
    assert float(one["row"][k]) == pytest.approx(float(four["row"][k]), rel=1e-3, abs=1e-4), k
