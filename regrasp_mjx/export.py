"""Export a trained policy to numpy: ``python -m regrasp_mjx.export RUN_OR_CHECKPOINT --out policy.npz``.

Writes the policy's weights, the observation normalizer and a metadata record (observation
layout and units, actions, control period, training config, source version) into one file that
``regrasp_mjx.deploy.policy.load_policy`` reads with numpy alone (format: that module's
docstring). ONNX export is not provided: the numpy file is the deployment format.
"""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np

from regrasp_mjx import cmdline
from regrasp_mjx.config import TrainConfig
from regrasp_mjx.deploy import policy as np_policy

OBS_UNITS = {
  "wrist_angle_rad": "rad",
  "object_pos_mm": "mm",
  "goal_pos_mm": "mm",
  "distance_mm": "mm",
  "object_vel_mm_s": "mm/s",
  "wrist_vel_rad_s": "rad/s",
}


def policy_layers(policy_params) -> list[tuple[np.ndarray, np.ndarray]]:
  """Flax MLP params -> [(w, b), ...] in layer order (hidden_0, hidden_1, ..., out).

  A gaussian head's last layer (2 outputs: mean, raw scale) is composed with
  networks.GAUSSIAN_TO_LOGITS, so the file holds the 3 logits of networks.policy_logits.
  """
  p = policy_params["params"]
  names = sorted((k for k in p if k.startswith("hidden_")), key=lambda k: int(k.split("_")[1]))
  layers = [(np.asarray(p[k]["kernel"]), np.asarray(p[k]["bias"])) for k in [*names, "out"]]
  w, b = layers[-1]
  if w.shape[1] == 2:
    from regrasp_mjx.networks import GAUSSIAN_TO_LOGITS  # jax and flax: only once a policy exists

    fw, fb = GAUSSIAN_TO_LOGITS
    layers[-1] = ((w @ fw).astype(np.float32), (b @ fw + fb).astype(np.float32))
  return layers


def export_policy(
  path, cfg: TrainConfig, policy_params, normalizer, seed_index: int = 0, extra: dict | None = None
) -> pathlib.Path:
  """Writes one seed's policy (params without the seed axis) as a numpy policy file."""
  obs_names = list(cfg.env.obs_names)
  meta = {
    "obs_names": obs_names,
    "obs_units": [OBS_UNITS[n] for n in obs_names],
    "actions": np_policy.action_labels(cfg.env.wrist_step_rad),
    "ctrl_dt_s": cfg.env.ctrl_dt,
    "wrist_step_rad": cfg.env.wrist_step_rad,
    "algo": cfg.algo,
    "config": cfg.to_dict(),
    "seed": cfg.seed + seed_index,
    **(extra or {}),
  }
  return np_policy.save_policy(
    path,
    policy_layers(policy_params),
    np.asarray(normalizer.mean),
    np.asarray(normalizer.std),
    cfg.net.obs_clip,
    meta,
  )


def main(argv=None) -> int:
  p = cmdline.Parser(prog="python -m regrasp_mjx.export", description=__doc__.split("\n")[0])
  p.add_argument("source", type=pathlib.Path, help="a run folder or a checkpoint file")
  p.add_argument("--out", type=pathlib.Path, required=True, help="output policy .npz")
  p.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds (default 0)")
  args = p.parse_args(argv)
  try:
    if args.seed_index < 0:
      raise ValueError(f"--seed-index {args.seed_index} out of range: must be >= 0")
    cmdline.check_output(args.out, "--out", "a policy .npz")
    if not args.source.exists():  # before importing jax: bad input fails in a second
      raise ValueError(f"{args.source}: no such run folder or checkpoint")
    if args.source.is_dir() and not (args.source / "config.json").is_file():
      raise ValueError(f"{args.source}: no config.json; not a regrasp_mjx run folder")
    src = args.source.resolve()
    ckpts = (src if src.is_dir() else src.parent.parent) / "checkpoints"
    if args.out.resolve().parent == ckpts:  # the source itself, or a file resume would read
      raise ValueError(f"--out {args.out}: inside the run's {ckpts}, which holds its checkpoints")
    from regrasp_mjx import run

    saved = run.load_run_state(args.source)
    cfg, s = saved.cfg, args.seed_index
    if not 0 <= s < cfg.seeds:
      raise ValueError(f"--seed-index {s} out of range: the run has {cfg.seeds} seeds")
    import jax

    one = jax.tree.map(lambda x: x[s], saved.state)
    record = saved.record  # what run.train's own export records, from the checkpoint
    last_eval = run.last_evals(record.get("rows", []), cfg.seeds)[s]
    # The demonstrations the run trained on, as its checkpoint names them: saved.demos hashes the
    # file as it is now, which a re-recording since would have changed.
    demos = record.get("demos") or saved.demos
    extra = run.policy_metadata(record["epoch"], last_eval, record.get("trained_on"), demos)
    extra["checkpoint"] = str(saved.path)
    export_policy(args.out, cfg, one.policy_params, one.normalizer, s, extra)
    print(f"wrote {args.out} from {saved.path}")
    return 0
  except (ValueError, OSError, json.JSONDecodeError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2


if __name__ == "__main__":
  sys.exit(main())
