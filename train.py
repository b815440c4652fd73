"""Train a re-grasp policy: ``python train.py`` (GAIL, cpu preset, training cuboid, shipped demos).

  python train.py --algo ppo --preset gpu --seeds 8
  python train.py --algo bc --demos demos/cuboid.npz --out runs/bc
  python train.py --resume runs/gail_cuboid_20261213-201500
  python train.py --help        # every hyperparameter, with its documentation

Ends by printing the evaluation success rate over random goals and where the run went.
"""

from __future__ import annotations

import time

_START = time.perf_counter()  # before the imports: "total" counts the whole process

import json  # noqa: E402
import os  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402

from regrasp_mjx import cli, cmdline, config, io  # noqa: E402
from regrasp_mjx.config import ALGOS, PRESETS, TrainConfig  # noqa: E402

DEFAULT_CACHE = pathlib.Path.home() / ".cache" / "regrasp_mjx" / "jax"


def parse(argv=None):
  p = cmdline.Parser(description=__doc__.split("\n")[0], formatter_class=cmdline.HelpFormatter)
  p.add_argument("--algo", choices=ALGOS, default=None, help="algorithm (default gail)")
  p.add_argument(
    "--preset", choices=sorted(PRESETS), default=None, help="hyperparameter preset (default: cpu)"
  )
  p.add_argument("--object", default=None, help="object to train on (default cuboid)")
  p.add_argument(
    "--friction",
    type=float,
    nargs=2,
    metavar=("LO", "HI"),
    default=None,
    help="randomize friction uniformly in [LO, HI]",
  )
  p.add_argument(
    "--mass",
    type=float,
    nargs=2,
    metavar=("LO_G", "HI_G"),
    default=None,
    help="randomize mass (g) uniformly in [LO_G, HI_G]",
  )
  p.add_argument(
    "--out",
    type=pathlib.Path,
    default=None,
    help="run folder (default runs/<algo>_<object>_<time>)",
  )
  p.add_argument("--resume", type=pathlib.Path, default=None, help="continue a run folder")
  p.add_argument("--no-progress", action="store_true", help="no progress bar")
  p.add_argument("--cache", type=pathlib.Path, default=DEFAULT_CACHE, help="JAX compilation cache")
  p.add_argument(
    "--xla-autotune",
    nargs="?",
    const="on",
    default="auto",
    choices=cmdline.AUTOTUNE_CHOICES,
    help="on: let XLA autotune GPU kernels and fuse GEMMs with Triton (its own default), which "
    "compiles 3-8 s longer and runs large batches faster; off: XLA_FLAGS gets "
    "cmdline.FAST_COMPILE_FLAGS (always cmdline.CPU_FLAGS); auto (default): on from "
    f"{cmdline.AUTOTUNE_MIN_BATCH:,} environments (seeds x num_envs) in runs long enough to repay "
    "the compile (cmdline.AUTOTUNE_MIN_ENV_STEPS) and without --target-success; a bare "
    "--xla-autotune is on",
  )
  cli.add_config_flags(p, skip={"algo", "preset"})
  return p.parse_args(argv)


def _planned_env_steps(cfg: TrainConfig) -> int:
  return cfg.seeds * cfg.epochs * cfg.env_steps_per_epoch


def xla_autotune(choice: str, cfg: TrainConfig) -> bool:
  """Whether ``cfg``'s run compiles with XLA's autotuning under ``--xla-autotune choice``
  (``cmdline.autotune`` on its environments, planned env steps, algorithm and target)."""
  batch = cfg.seeds * cfg.num_envs
  target = cfg.target_success > 0
  return cmdline.autotune(choice, batch, _planned_env_steps(cfg), cfg.algo, target)


def build_config(args) -> TrainConfig:
  ov = cli.overrides(args)
  if args.algo:
    ov.setdefault("top", {})["algo"] = args.algo
  env_ov = ov.setdefault("env", {})
  given = [
    (flag, field, tuple(value) if isinstance(value, list) else value)
    for flag, field, value in (
      ("--object", "object", args.object),
      ("--friction", "friction_range", args.friction),
      ("--mass", "mass_range_g", args.mass),
    )
    if value is not None
  ]
  for flag, field, value in given:
    if field in env_ov:
      raise ValueError(f"{flag} and --env.{field.replace('_', '-')} set the same field; give one")
    env_ov[field] = value
  # Each checked alone, so that an error names --friction, not --env.friction-range.
  config.check_env_flags(
    env_ov.get("object", "cuboid"),
    [(flag, cli.show_value(value), {field: value}) for flag, field, value in given],
  )
  cfg = PRESETS[args.preset or "cpu"](**({"algo": args.algo} if args.algo else {}))
  return cli.apply(cfg, ov)  # each section's check, its message led by the flag


def _config_flags_given(args) -> set[str]:
  """The flags given that would set a TrainConfig field (a run's config.json holds them)."""
  given = {
    f"--{sec + '.' if sec != 'top' else ''}{name.replace('_', '-')}"
    for sec, fields in cli.overrides(args).items()
    for name in fields
  }
  for name in ("algo", "preset", "object", "friction", "mass", "out"):
    if getattr(args, name) is not None:
      given.add(f"--{name}")
  return given


def _nonfinite_count(metrics_csv: pathlib.Path) -> float:
  """Sum of train/nonfinite over the epochs and seeds of a run's metrics.csv."""
  import csv

  with open(metrics_csv, newline="") as f:
    return sum(float(r["train/nonfinite"] or 0) for r in csv.DictReader(f))


def main(argv=None) -> int:
  args = parse(argv)
  try:
    if args.resume is not None:
      fixed = _config_flags_given(args) - {"--epochs"}
      if fixed:
        raise ValueError(
          f"--resume {args.resume} continues the run's own config.json; {', '.join(sorted(fixed))} "
          "cannot change it (only --epochs can; start a new run with --out for other settings)"
        )
      cfg_path = args.resume / "config.json"
      if not cfg_path.is_file():
        raise ValueError(f"--resume {args.resume}: no config.json there; not a run folder")
      cfg = TrainConfig.load(cfg_path)
      if args.__dict__.get("top.epochs") is not None:
        import dataclasses

        cfg = dataclasses.replace(cfg, epochs=args.__dict__["top.epochs"])
      out = args.resume
    else:
      cfg = build_config(args)
      out = args.out
      if out is not None:
        cmdline.check_output(out, "--out")
        if out.exists() and any(out.iterdir()):
          raise ValueError(
            f"--out {out} exists and is not empty; use --resume {out} to continue it"
          )
    if cfg.demos and os.path.isdir(cfg.demos):
      raise ValueError(f"--demos {cfg.demos}: is a directory, expected a demonstrations .npz")
    if cfg.demos and not os.path.isfile(cfg.demos):
      raise ValueError(f"--demos {cfg.demos}: no such file")
    cmdline.check_output(args.cache, "--cache")
    if out is None:  # the checks passed: a folder of this run's own (-2, -3: same second)
      stamp = time.strftime("%Y%m%d-%H%M%S")
      base = pathlib.Path("runs") / f"{cfg.algo}_{cfg.env.object}_{stamp}"
      cmdline.check_output(base, "run folder")  # runs/ a file, say
      out = io.new_folder(base)
  except (ValueError, TypeError, OSError, json.JSONDecodeError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2

  tuned = xla_autotune(args.xla_autotune, cfg)
  if tuned and args.xla_autotune == "auto":
    print(
      f"XLA autotuning on for {cfg.seeds * cfg.num_envs:,} environments and "
      f"{_planned_env_steps(cfg):,} env steps (auto from {cmdline.AUTOTUNE_MIN_BATCH:,} and "
      f"{cmdline.AUTOTUNE_MIN_ENV_STEPS[cfg.algo]:,} for {cfg.algo} on a GPU; --xla-autotune off "
      "compiles faster)"
    )
  cmdline.start_jax(args.cache, tuned)  # the CUDA context starts during the imports
  import jax

  from regrasp_mjx import run

  try:
    res = run.train(
      cfg,
      out,
      resume=args.resume is not None,
      progress=not args.no_progress,
      made_folder=args.resume is None and args.out is None,  # the default folder made above
    )
  except (ValueError, OSError, run.TrainingError) as e:  # OSError: a full disk, say
    print(f"error: {e}", file=sys.stderr)
    return 2
  succ = ", ".join(f"{s:.2f}" for s in res.eval_success)
  print(
    f"{cfg.algo} on {cfg.env.object}: eval success {succ} over {cfg.eval_envs} random goals "
    f"after {res.epochs} epochs, {res.env_steps:,.0f} env steps"
  )
  total = time.perf_counter() - _START
  print(
    f"compile {res.compile_s:.1f} s, training {res.train_s - res.resumed_train_s:.1f} s"
    + (f" (and {res.resumed_train_s:.1f} s before the resume)" if res.resumed_train_s else "")
    + f", evaluation {res.eval_s:.1f} s"
    + (f" ({res.overlap_s:.1f} s of it while compiling)" if res.overlap_s >= 0.05 else "")
    + f", logging, checkpoints and export {res.host_s:.1f} s, total {total:.1f} s "
    f"(start-up {total - res.wall_s:.1f} s, set-up {res.setup_s:.1f} s, "
    f"of which backend {res.backend_s:.1f} s)"
  )
  stats = getattr(jax.devices()[0], "memory_stats", lambda: None)() or {}
  if stats.get("peak_bytes_in_use"):
    print(f"peak device memory {stats['peak_bytes_in_use'] / 2**30:.2f} GiB")
  nonfinite = _nonfinite_count(res.run_dir / "metrics.csv")
  if nonfinite:
    print(f"non-finite physics states: {nonfinite:,.0f} (each ended its episode and was reset)")
  print(f"run folder: {res.run_dir}  (policy: {res.run_dir / 'policy.npz'})")
  return 0


if __name__ == "__main__":
  sys.exit(main())
