"""The error contract of every command: bad input is one ``error: ...`` line and exit status 2.

argparse's own errors (an unknown flag, an invalid choice, a missing argument) print a usage
block first, which for ``train.py`` runs to a hundred lines; ``Parser`` prints only the error
line, as the commands do for the errors they find themselves. Standard library only (jax is
imported inside the functions that need it), so the deployment package uses it too.
``preload``, ``start_jax`` (``xla_flags``, ``use_compilation_cache``, ``start_backend``)
and ``wait_backend`` are the commands' other start-up helpers; ``compile_clock`` is the
benchmarks' count of JAX's compiling.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import pathlib
import platform
import sys
import threading


class Parser(argparse.ArgumentParser):
  """argparse with its usage errors as one ``error: ...`` line on stderr and exit status 2."""

  def error(self, message: str):
    print(f"error: {' '.join(message.split())}", file=sys.stderr)
    sys.exit(2)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
  """Shows a flag's default only where it says something: not for ``None`` (the flag is unset,
  its help says what then happens), not for a switch's ``False``, not twice."""

  def _get_help_string(self, action):
    if action.default in (None, False, argparse.SUPPRESS) or "default" in (action.help or ""):
      return action.help
    return super()._get_help_string(action)


def cpu_description() -> str:
  """The host CPU as /proc/cpuinfo names it, with its family and model and whether it has
  AVX-512 ("AMD EPYC (family 26, model 2, AVX-512)"); ``platform.processor()`` elsewhere. CPU
  training repeats its weights bit for bit on one machine but not across CPU models (README,
  "The paper's preset"), so the benchmarks and exported policies record it."""
  fields = {}
  try:
    for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
      key, _, value = line.partition(":")
      key = key.strip()
      if key in ("model name", "cpu family", "model", "flags") and key not in fields:
        fields[key] = value.strip()
      if key == "flags":
        break
  except OSError:
    pass
  if "model name" not in fields:
    return platform.processor() or platform.machine()
  avx512 = ", AVX-512" if "avx512f" in fields.get("flags", "").split() else ""
  return (
    f"{fields['model name']} (family {fields.get('cpu family', '?')}, "
    f"model {fields.get('model', '?')}{avx512})"
  )


def bench_meta() -> dict:
  """What a benchmark's JSON says of where it ran: the first device, its platform, jax's and
  Python's versions and the date (jax imported here)."""
  import time

  import jax

  device = jax.devices()[0]
  return {
    "device": str(device.device_kind),
    "platform": device.platform,
    "jax": jax.__version__,
    "python": platform.python_version(),
    "date": time.strftime("%Y-%m-%d"),
  }


def package_versions(names) -> dict:
  """Installed distribution versions by name (None where one is not installed)."""
  from importlib import metadata

  out = {}
  for name in names:
    try:
      out[name] = metadata.version(name)
    except metadata.PackageNotFoundError:
      out[name] = None
  return out


def check_fields(obj, positive: tuple[str, ...] = (), non_negative: tuple[str, ...] = ()) -> None:
  """ValueError naming the first of ``obj``'s fields ``positive`` (``non_negative``) that is not
  finite and > 0 (>= 0). Written as not (finite and ...): a NaN fails every comparison, so a
  bare ``x < 0`` lets it through (a NaN timeout is one that never expires)."""
  for names, op, ok in ((positive, ">", lambda v: v > 0), (non_negative, ">=", lambda v: v >= 0)):
    for name in names:
      v = getattr(obj, name)
      if not (math.isfinite(v) and ok(v)):
        raise ValueError(f"{name} must be finite and {op} 0, got {v}")


def check_output(path, flag: str, expected: str = "") -> None:
  """Raises ``ValueError`` unless ``path`` can be written: a file path when ``expected`` names
  the file (``"a policy .npz"``), a folder when it is empty. Creates nothing, so a command
  checks its outputs before it spends minutes computing what goes in them; the folders above
  ``path`` may be missing (the command makes them), but the nearest existing one must be a
  writable folder."""
  path = pathlib.Path(path)
  if expected and path.is_dir():
    raise ValueError(f"{flag} {path}: is a directory, expected {expected} path")
  if not expected and path.exists() and not path.is_dir():
    raise ValueError(f"{flag} {path}: is a file, not a folder")
  above = path.parent if expected or not path.exists() else path
  while not above.exists() and above != above.parent:
    above = above.parent
  if not above.is_dir():
    raise ValueError(f"{flag} {path}: {above} is a file, so nothing can be made under it")
  if not os.access(above, os.W_OK | os.X_OK):
    raise ValueError(f"{flag} {path}: {above} is not writable")


def available_memory() -> int | None:
  """Bytes of memory free for this process (Linux: MemAvailable), None where unknown."""
  try:
    with open("/proc/meminfo") as f:
      for line in f:
        if line.startswith("MemAvailable:"):
          return int(line.split()[1]) * 1024
  except (OSError, ValueError, IndexError):
    pass
  return None


def use_compilation_cache(path: pathlib.Path) -> None:
  """Points JAX's persistent compilation cache at ``path`` (created), for programs that took
  over a second to compile. jax is imported here, not at module level (see above)."""
  import jax

  path.mkdir(parents=True, exist_ok=True)
  jax.config.update("jax_compilation_cache_dir", str(path))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


FAST_COMPILE_FLAGS = ("--xla_gpu_enable_triton_gemm=false", "--xla_gpu_autotune_level=0")
"""XLA flags that cut a GPU compile of the training programs by about a third: no Triton GEMM
fusions and no autotuning of kernels (H200: 23-27 s -> 16-23 s; BENCHMARKS.md). The CPU
ignores them."""

AUTOTUNE_CHOICES = ("auto", "on", "off")
"""train.py's ``--xla-autotune`` values (a bare ``--xla-autotune`` is ``on``)."""
AUTOTUNE_MIN_BATCH = 16_384
"""From this many environments (seeds x num_envs) ``--xla-autotune auto`` may keep XLA's GPU
autotuning and Triton GEMMs; below it they gave 1.5-4.7% at the gpu preset's 4,096 (H200), less
than the compile they cost in a run to 0.95."""
AUTOTUNE_MIN_ENV_STEPS = {"ppo": 25_000_000, "gail": 40_000_000}
"""...and only for runs planned this long (seeds x epochs x env steps per epoch; BC, which does not
act while learning, never): where the extra compiling is repaid. On an H100 autotuning made PPO's
epochs 13% faster at 16,384 environments and 20% at 65,536 for 3.4-4.0 s more compiling, repaid
after 24-27M env steps; GAIL's 15-25% at 16,384-65,536 for 5.6-8.1 s more, repaid after 29-48M
(BENCHMARKS.md "XLA's autotuning at large batches"). The planned length, not what is left of it:
a resumed run compiles under the same flags, so its programs come from the persistent cache. A
run with a success target counts as short: the ones measured stopped after 4-8 epochs, before
the compile was repaid (GAIL at 16,384 to 0.95: 36.4 s untuned, 41.1 s tuned)."""


def autotune(choice: str, batch: int, env_steps: int, algo: str, target: bool = False) -> bool:
  """Whether a run of ``batch`` environments (seeds x num_envs) and ``env_steps`` planned
  environment steps (all seeds), stopping at a success target if ``target``, compiles with XLA's
  autotuning under ``--xla-autotune choice`` (``AUTOTUNE_CHOICES``)."""
  if choice not in AUTOTUNE_CHOICES:
    raise ValueError(f"--xla-autotune {choice}: expected one of {', '.join(AUTOTUNE_CHOICES)}")
  if choice != "auto":
    return choice == "on"
  least = AUTOTUNE_MIN_ENV_STEPS.get(algo)
  long_run = least is not None and env_steps >= least and not target
  return long_run and batch >= AUTOTUNE_MIN_BATCH


CPU_FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=-reduce",)
"""XLA:CPU flags for the physics' run time: no YNNPACK fusions of reductions. XLA:CPU makes
YNNPACK kernels of MJX's small per-environment reductions (the solver's ``[n, 14, 3] -> [n, 3]``
sums), up to 2.8x slower per call under a seed axis of one than without; without them the batched
simulation ran 1.5-1.7x faster at 1,024 environments, the eval sweep 1.55x and the vmapped
physics 1.16-1.48x faster than the indexed (2-core CPU; BENCHMARKS.md "The CPU's YNNPACK
reductions"). GPU programs ignore it. ``XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=+reduce``
keeps XLA's default."""


def xla_flags(environ=os.environ, gpu_compile: bool = True) -> str:
  """Adds each of ``CPU_FLAGS`` and, with ``gpu_compile``, ``FAST_COMPILE_FLAGS`` to
  ``XLA_FLAGS`` unless it already sets that flag.

  XLA reads ``XLA_FLAGS`` once, when jax starts its backends; JAX's compilation cache keys
  hash it at every compile. Once the backends run (``train.main`` called from a process that
  already computed), the flags could no longer apply and would only change the cache keys, so
  ``XLA_FLAGS`` is then left as it is. Returns its value.
  """
  bridge = sys.modules.get("jax._src.xla_bridge")
  if environ is os.environ and bridge is not None and bridge.backends_are_initialized():
    return environ.get("XLA_FLAGS", "")
  flags = environ.get("XLA_FLAGS", "").split()
  given = {f.split("=", 1)[0] for f in flags}
  wanted = CPU_FLAGS + (FAST_COMPILE_FLAGS if gpu_compile else ())
  flags += [f for f in wanted if f.split("=", 1)[0] not in given]
  environ["XLA_FLAGS"] = " ".join(flags)
  return environ["XLA_FLAGS"]


def cpu_flags_set(environ=os.environ) -> bool:
  """Whether ``XLA_FLAGS`` holds each of ``CPU_FLAGS`` as given there (``xla_flags`` adds
  them): ``training.over_seeds`` picks its CPU form by it."""
  return set(CPU_FLAGS) <= set(environ.get("XLA_FLAGS", "").split())


COMPILE_EVENTS = (
  "/jax/core/compile/jaxpr_trace_duration",
  "/jax/core/compile/jaxpr_to_mlir_module_duration",
  "/jax/core/compile/backend_compile_duration",
)
"""JAX's monitoring events of tracing, lowering to MLIR and XLA's compilation, in that order."""


def compile_clock(on_event=None) -> dict:
  """Sums, from now on, the seconds of JAX's ``COMPILE_EVENTS`` and counts its compilations.

  Returns the live totals ``{"s": seconds, "compiles": n, EVENT: seconds, ...}``; ``on_event``
  (event, seconds, fun_name) is called for each event as well. jax is imported here.
  """
  import jax

  clock = {"s": 0.0, "compiles": 0, **dict.fromkeys(COMPILE_EVENTS, 0.0)}

  def listener(event, duration, **kwargs):
    if event not in COMPILE_EVENTS:
      return
    clock["s"] += duration
    clock[event] += duration
    clock["compiles"] += event == COMPILE_EVENTS[-1]
    if on_event is not None:
      on_event(event, duration, kwargs.get("fun_name", ""))

  jax.monitoring.register_event_duration_secs_listener(listener)
  return clock


_BACKEND_START: dict = {}
"""``start_backend``'s thread and, once it has failed, its error (one per process)."""


def start_backend() -> None:
  """Starts jax's backends (``jax.devices()``) in a background thread; ``wait_backend`` joins it.

  On a GPU the start is the CUDA context's: 2.0 s of train.py's set-up on the H100, which came
  after 4.3 s of imports (MJX, Brax, flax, optax). jaxlib creates XLA's client outside the GIL
  (``get_c_api_client``), so ``start_jax`` calls this once ``XLA_FLAGS`` and the cache are set,
  and the command imports the rest meanwhile. A failed start is kept for ``wait_backend`` to raise: jax
  keeps the backends that started before a failing one, so a second ``jax.devices()`` could
  return those without the error.
  """
  import jax

  def work():
    try:
      jax.devices()
    except BaseException as e:  # noqa: BLE001 - raised again by wait_backend
      _BACKEND_START["error"] = e

  thread = threading.Thread(target=work, name="regrasp_mjx-backend", daemon=True)
  _BACKEND_START["thread"] = thread
  thread.start()


def start_jax(cache: pathlib.Path, xla_autotune: bool = False) -> None:
  """A command's jax start, in the order it needs: ``XLA_FLAGS`` (``xla_flags``, with
  ``FAST_COMPILE_FLAGS`` unless ``xla_autotune``) before the backend that reads them, the
  compilation cache at ``cache``, then the backend's start in a thread (``start_backend``) while
  the command imports the rest."""
  xla_flags(gpu_compile=not xla_autotune)
  use_compilation_cache(cache)
  start_backend()


def wait_backend() -> list:
  """Waits for ``start_backend``'s thread if one runs, raises its error if it failed, and
  returns ``jax.devices()`` (which starts the backends here when no thread did)."""
  import jax

  thread = _BACKEND_START.pop("thread", None)
  if thread is not None:
    thread.join()
    error = _BACKEND_START.pop("error", None)
    if error is not None:
      raise error
  return jax.devices()


def preload(*modules: str) -> threading.Thread:
  """Imports ``modules`` in a background thread and returns it (join it before use).

  matplotlib and TensorBoard's writer take a second or more each to import; XLA compiles and
  runs outside the GIL, so importing them meanwhile takes them off a command's wall-clock time.
  ``matplotlib.pyplot`` is imported with the Agg backend. Missing modules are skipped (the
  caller's own import then reports or tolerates them).
  """

  def work():
    for name in modules:
      try:
        if name == "matplotlib.pyplot":
          import matplotlib

          matplotlib.use("Agg")
        importlib.import_module(name)
      except ImportError:
        pass

  thread = threading.Thread(target=work, name="regrasp_mjx-preload", daemon=True)
  thread.start()
  return thread
