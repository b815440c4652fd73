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

SCRIPT = """
import json, sys, jax
from regrasp_mjx import run
from regrasp_mjx.config import EnvConfig, PPOConfig, TrainConfig
cfg = TrainConfig.cpu(algo="gail", env=EnvConfig(episode_steps=60), num_envs=16, unroll_length=8,
                      updates_per_epoch=4, epochs=1, eval_envs=8,
                      ppo=PPOConfig(num_minibatches=2, update_epochs=1))
res = run.train(cfg, sys.argv[1], progress=False, log=lambda *_: None)
import csv
rows = list(csv.DictReader(open(sys.argv[1] + "/metrics.csv")))
print(json.dumps({"devices": len(jax.devices()), "row": rows[-1]}))
"""


def _run(tmp_path, n_devices):
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={n_devices}"
  out = tmp_path / f"run{n_devices}"
  r = subprocess.run(
    [sys.executable, "-c", SCRIPT, str(out)], capture_output=True, text=True, env=env, timeout=900
  )
  assert r.returncode == 0, r.stderr[-2000:]
  return json.loads(r.stdout.strip().splitlines()[-1])


def test_four_devices_match_one(tmp_path):
  one, four = _run(tmp_path, 1), _run(tmp_path, 4)
  assert one["devices"] == 1 and four["devices"] == 4
  for k in ("env_steps", "episodes", "train/success_rate", "eval/success"):
    assert float(one["row"][k]) == pytest.approx(float(four["row"][k]), abs=1e-6), k
  for k in ("disc/d_policy", "ppo/loss", "reward/env"):
    assert float(one["row"][k]) == pytest.approx(float(four["row"][k]), rel=1e-3, abs=1e-4), k
