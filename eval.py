"""Evaluate policies and the scripted expert on the paper's Table 4 grid: ``python eval.py POLICY``.

  python eval.py runs/gail_cuboid_20261213-201500            # a run folder (its policy.npz)
  python eval.py policies/gail_cuboid.npz hold --objects cuboid --trials 20
  python eval.py run/checkpoints/ckpt_000020.npz --friction 0.2 --mass 150 --goals -40 40
  python eval.py policy.npz --obs-noise 0 1 2 --obs-delay 0 2   # robustness sweep
  python eval.py policy.npz --objects cuboid hammer --video 2   # MP4s in eval_out/videos

POLICY is a run folder, a checkpoint, a numpy policy file, ``expert`` or ``hold`` (always
action 0); the expert is always evaluated. Default grid: objects cuboid and cylinder (Table 4)
plus hammer, cuboid_real and cylinder_real, friction 0.1 0.3 0.5, mass 120 150 200 g (the
hammer's own 255 g is not on it), 50 random goals from |G| in [30, 50] mm per cell. Each object
and each combination of --grip-latency, --obs-noise and --obs-delay (static settings) is one
compiled program; friction, mass and goals are traced and share it. An object's grid of more
than --max-batch trials (policies x trials) runs in chunks of one shape through that program.

The traced programs are kept in CACHE/regrasp_programs (``jax.export``) beside JAX's compilation
cache (``--cache``), so a second invocation of the same grid shapes neither traces nor compiles.

Writes OUT/table.txt, results.json, results.csv, heatmap_<policy>.png and
trajectories_<policy>.png (and videos/ with --video) and prints the success table, the compile
time and the run time. --video N renders N trials per policy (trial j on object j mod the
number of objects, spread over its cells, first static setting); it needs an OpenGL backend:
MUJOCO_GL=egl on a GPU, or osmesa (libosmesa6) on a headless CPU, which is tried when no
backend or display is set. Bad arguments: one ``error: ...`` line on stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import time
from typing import Any

from regrasp_mjx import cmdline

DEFAULT_CACHE = pathlib.Path.home() / ".cache" / "regrasp_mjx" / "jax"
GL_ERROR = (
  "--video needs an OpenGL backend: set MUJOCO_GL=egl (GPU) or install libosmesa6 and use "
  "MUJOCO_GL=osmesa"
)
# Creates one tiny offscreen context, the step that fails when a backend's library is missing.
_GL_PROBE = (
  "import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
  "r = mujoco.Renderer(m, 8, 8); r.render(); r.close()"
)


def parse(argv=None) -> argparse.Namespace:
  p = cmdline.Parser(
    description=__doc__.split("\n")[0],
    formatter_class=argparse.RawDescriptionHelpFormatter,
    epilog="\n".join(__doc__.split("\n")[2:]),
  )
  p.add_argument("policies", nargs="*", metavar="POLICY", help="run folder, checkpoint, .npz, hold")
  p.add_argument("--objects", nargs="*", default=None, help="objects (default: all five)")
  p.add_argument("--friction", nargs="*", type=float, default=None, help="friction values")
  p.add_argument("--mass", nargs="*", type=float, default=None, help="masses in g")
  p.add_argument("--trials", type=int, default=None, help="trials per cell (default 50)")
  p.add_argument(
    "--goals",
    nargs="*",
    type=float,
    default=None,
    help="explicit goals in mm instead of random ones (cycled to --trials, which defaults to "
    "their number)",
  )
  p.add_argument("--seed", type=int, default=0, help="seed of the goals and noise keys")
  p.add_argument(
    "--max-batch",
    type=int,
    default=None,
    help="most trials (policies x trials) one program call steps; an object's grid with more "
    "runs in chunks of this size through one program (default 262,144 on a GPU, 16,384 on a CPU)",
  )
  p.add_argument("--grip-latency", nargs="*", type=float, default=[0.0], help="grip latencies s")
  p.add_argument("--obs-noise", nargs="*", type=float, default=[0.0], help="obs noise std mm")
  p.add_argument("--obs-delay", nargs="*", type=int, default=[0], help="obs delays in steps")
  p.add_argument(
    "--static-friction-ratio",
    nargs="*",
    type=float,
    default=[1.0],
    help="static over sliding friction, each in [1, 3] (--friction is the sliding one; default 1: "
    "MuJoCo's one coefficient)",
  )
  p.add_argument("--obs-velocities", action="store_true", help="6-D observations (with velocities)")
  p.add_argument(
    "--success-after-grip",
    action="store_true",
    help="report success after the grip closed and the object settled (default: the paper's)",
  )
  p.add_argument(
    "--video", type=int, default=0, metavar="N", help="render N trials per policy to MP4"
  )
  p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("eval_out"), help="output folder")
  p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
  p.add_argument("--cache", type=pathlib.Path, default=DEFAULT_CACHE, help="JAX compilation cache")
  p.add_argument(
    "--xla-autotune",
    action="store_true",
    help="let XLA autotune GPU kernels and fuse GEMMs with Triton (its own default): compiles "
    "longer, may run a few percent faster; off, XLA_FLAGS gets cmdline.FAST_COMPILE_FLAGS (and "
    "always cmdline.CPU_FLAGS)",
  )
  return p.parse_args(argv)


def choose_gl() -> str | None:
  """Sets MUJOCO_GL for offscreen rendering before mujoco is imported; returns an error or None.

  An explicit MUJOCO_GL or a display is kept; otherwise osmesa, then egl, is tried. Each
  candidate is tried in a subprocess: MuJoCo fixes its backend at import, and a backend whose
  library is missing fails only when the first context is made.
  """
  if "mujoco" in sys.modules:  # called in-process after an import: the backend is fixed
    return None
  if os.environ.get("MUJOCO_GL"):
    candidates = [os.environ["MUJOCO_GL"]]
  elif os.environ.get("DISPLAY") or os.environ.get("PYOPENGL_PLATFORM"):
    candidates = [""]
  else:
    candidates = ["osmesa", "egl"]
  for gl in candidates:
    env = dict(os.environ)
    if gl:
      env["MUJOCO_GL"] = gl
    try:
      r = subprocess.run(
        [sys.executable, "-c", _GL_PROBE], env=env, capture_output=True, timeout=120
      )
    except (OSError, subprocess.TimeoutExpired):
      continue
    if r.returncode == 0:
      if gl:
        os.environ["MUJOCO_GL"] = gl
      return None
  return GL_ERROR


def build(args: argparse.Namespace) -> tuple[Any, Any]:
  """(Grid, EnvConfig) from the flags; raises ValueError for a bad grid or policy path."""
  from regrasp_mjx import evaluation as ev
  from regrasp_mjx.config import EnvConfig

  if args.trials is not None and args.trials < 1:
    raise ValueError(f"--trials must be >= 1, got {args.trials}")
  if args.video < 0:
    raise ValueError(f"--video must be >= 0, got {args.video}")
  ev.check_max_batch(args.max_batch, "--max-batch")
  cmdline.check_output(args.out, "--out")
  cmdline.check_output(args.cache, "--cache")
  trials = args.trials
  if trials is None:
    trials = len(args.goals) if args.goals else ev.DEFAULT_TRIALS
  grid = ev.Grid(
    objects=tuple(ev.DEFAULT_OBJECTS if args.objects is None else args.objects),
    friction=tuple(ev.DEFAULT_FRICTION if args.friction is None else args.friction),
    mass_g=tuple(ev.DEFAULT_MASS_G if args.mass is None else args.mass),
    trials=trials,
    goals_mm=None if args.goals is None else tuple(args.goals),
    seed=args.seed,
    grip_latency_s=tuple(args.grip_latency),
    obs_noise_mm=tuple(args.obs_noise),
    obs_delay_steps=tuple(args.obs_delay),
    static_friction_ratio=tuple(args.static_friction_ratio),
    success_after_grip=args.success_after_grip,
  )
  for spec in args.policies:
    ev.check_policy_spec(spec)
  return grid, EnvConfig(obs_velocities=args.obs_velocities)


def trial_outcome(result, run, p: int, k: int) -> str:
  """Policy p's trial k as the table counts it, ``success`` or ``fail``: the settled criterion
  with --success-after-grip, else the paper's (a grip command), as
  ``evaluation.plot_trajectories`` captions its panels."""
  s = run.summary
  won = s["settled_success"][p, k] if result.grid.success_after_grip else s["grip_step"][p, k] >= 0
  return "success" if won else "fail"


def video_stem(policy: str, obj: str, mu: float, mass_g: float, goal_mm: float, k: int) -> str:
  """A recorded trial's file name: its setting, and its trial index ``k``, without which trials
  of one cell and goal (explicit goals, or random ones equal to the millimetre) would share it."""
  from regrasp_mjx import evaluation as ev

  return ev.safe_name(f"{policy}_{obj}_mu{mu:g}_m{mass_g:g}_g{goal_mm:.0f}mm_t{k}")


def render_videos(result, out_dir: pathlib.Path, log=print) -> list[pathlib.Path]:
  """One video per recorded trial and policy (the trials the sweep kept the qpos of)."""
  from regrasp_mjx import render

  paths = []
  for run in result.runs:
    if run.setting != result.grid.settings[0]:
      continue
    for p, name in enumerate(run.policies):
      for r, k in enumerate(run.video_k):
        end = int(run.summary["end_step"][p, k])
        ok = trial_outcome(result, run, p, k)
        mu, mass, goal = float(run.friction[k]), float(run.mass_g[k]), float(run.goal_mm[k])
        stem = video_stem(name, run.object, mu, mass, goal, k)
        path = render.render_trial(
          run.object,
          run.qpos[: end + 1, p, r],
          out_dir / "videos" / f"{stem}.mp4",
          goal_mm=goal,
          caption=f"{name}: {run.object}, mu {mu:g}, {mass:g} g ({ok})",
          ctrl_dt=run.ctrl_dt,
        )
        log(f"video: {path}")
        paths.append(path)
  return paths


def main(argv=None) -> int:
  wall0 = time.perf_counter()
  args = parse(argv)
  if args.video > 0:  # before build, which imports mujoco: its backend is fixed at import
    err = choose_gl()
    if err:
      print(f"error: {err}", file=sys.stderr)
      return 2
  try:
    grid, env_cfg = build(args)
  except ValueError as e:
    print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
    return 2

  if not args.no_plots:
    cmdline.preload("matplotlib.pyplot")  # while the programs load and run
  cmdline.start_jax(args.cache, args.xla_autotune)  # the CUDA context starts during the imports
  import jax

  from regrasp_mjx import evaluation as ev

  cmdline.wait_backend()
  try:
    policies = ev.load_policies(args.policies)
    evaluator = ev.Evaluator(program_dir=ev.program_store(args.cache), max_batch=args.max_batch)
    result = evaluator.sweep(policies, grid, env_cfg, video=args.video, log=print)
  except ValueError as e:
    print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
    return 2
  print()
  print(f"criterion: {ev.criterion_text(grid, env_cfg)}")
  print(ev.format_table(result.records, "success"))
  print()
  t_write = time.perf_counter()
  try:  # the table is printed first: a full disk here loses the files, not the sweep
    paths = ev.write_outputs(result, args.out, plots=not args.no_plots)
  except OSError as e:
    print(f"error: writing the results into {args.out}: {e}", file=sys.stderr)
    return 2
  write_s = time.perf_counter() - t_write
  n_trials = len(result.policies) * sum(len(r.friction) for r in result.runs)
  print(
    f"compile {result.compile_s:.1f} s ({result.compiled} of {result.programs} programs compiled, "
    f"{result.loaded} of them read from the program store untraced), "
    f"sweep run {result.run_s:.1f} s for {n_trials} trials ({jax.devices()[0].device_kind})"
  )
  if args.video > 0:
    try:
      render_videos(result, args.out)
    except OSError as e:  # a full disk, a video OpenCV wrote short: not the OpenGL backend
      print(f"error: writing the videos into {args.out}: {e}", file=sys.stderr)
      return 2
    except (ImportError, RuntimeError, AttributeError) as e:
      print(f"error: {GL_ERROR} ({type(e).__name__}: {str(e).splitlines()[0]})", file=sys.stderr)
      return 2
  plots = "" if args.no_plots else ", heat maps and trajectory plots"
  print(f"wrote {paths['table']}, {paths['json'].name}, {paths['csv'].name}{plots} in {args.out}")
  total = time.perf_counter() - wall0
  rest = total - result.compile_s - result.run_s - write_s
  print(
    f"total wall time {total:.1f} s: programs {result.compile_s:.1f} s, sweep {result.run_s:.1f} s, "
    f"writing results {write_s:.1f} s, start-up and the rest {rest:.1f} s"
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
