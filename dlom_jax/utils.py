"""Small shared helpers: compilation cache, provenance, atomic writes."""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable


def enable_compilation_cache(path: str | None = None) -> None:
  """Turns on XLA's persistent compilation cache (MJX compiles take minutes on a CPU)."""
  import jax

  path = path or os.environ.get("DLOM_JAX_CACHE", str(Path.home() / ".cache" / "dlom_jax" / "xla"))
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


_MJX_FLAG = "--xla_gpu_autotune_level=0"  # what mjx_xla_flags adds


def mjx_xla_flags() -> None:
  """Adds XLA flags that shorten GPU compiles of MJX programs, unless XLA_FLAGS sets them.

  Call before JAX initialises its backends. ``--xla_gpu_autotune_level=0`` cut the
  compile of the paper's collection program from 64 s to 49 s on an H200, with no
  slower simulation (results/collect_paper_flags.json): MJX's many tiny matrix products
  gain nothing from autotuning. It has no effect on the CPU.
  """
  flags = os.environ.get("XLA_FLAGS", "")
  if "xla_gpu_autotune_level" not in flags:
    os.environ["XLA_FLAGS"] = (flags + " " + _MJX_FLAG).strip()


def user_xla_flags() -> str:
  """XLA_FLAGS without the flag :func:`mjx_xla_flags` adds: what the user set, so that a
  timing measured in a process of its own (with autotuning) still matches the episodes'."""
  return " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f != _MJX_FLAG)


def concrete(x: Any, dtype: Any = None) -> Any:
  """``x`` as a numpy array, or None where it is traced (inside ``jit`` or ``vmap``) and so
  cannot be read: the host-side checks of a value that may also arrive traced."""
  import jax
  import numpy as np

  try:
    return np.asarray(x, dtype)
  except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
    return None


def non_finite_rows(a: Any) -> Any:
  """Indices along the leading axis of ``a`` (N, ...) whose entries are not all finite."""
  import numpy as np

  a = np.asarray(a)
  return np.nonzero(~np.isfinite(a.reshape(len(a), -1)).all(axis=1))[0]


def git_commit() -> str:
  """The checkout's commit, with ``-dirty`` when there are uncommitted changes (outside
  ``results/``) or files git does not track in the code's folders (``CODE_DIRS``).

  ``DLOM_JAX_COMMIT`` overrides it, for copies of the tree without their git history.
  """
  if os.environ.get("DLOM_JAX_COMMIT"):
    return os.environ["DLOM_JAX_COMMIT"]
  return _commit_of(Path(__file__).resolve().parent.parent)


# Where a file that git does not track still changes what a run computes: a new module, a
# checkpoint. Untracked files elsewhere (notes, scratch runs) leave a run's commit clean.
CODE_DIRS = ("dlom_jax", "experiments", "pretrained")


def _commit_of(root: Path) -> str:
  try:
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                            text=True, check=True).stdout.strip()
    # Results written by earlier commands (results/) are not code: a run that reads the
    # results of another is still a run of this commit.
    changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--",
                              ".", ":!results"], cwd=root, capture_output=True, text=True,
                             check=True).stdout.strip()
    untracked = subprocess.run(["git", "ls-files", "--others", "--exclude-standard", "--",
                                *CODE_DIRS], cwd=root, capture_output=True, text=True,
                               check=True).stdout.strip()
    return commit + ("-dirty" if changed or untracked else "")
  except (OSError, subprocess.CalledProcessError):
    return "unknown"


def device_info() -> dict[str, Any]:
  import jax

  devices = jax.devices()
  return {
      "backend": jax.default_backend(),
      "devices": [d.device_kind for d in devices],
      "n_devices": len(devices),
      "cpu_count": os.cpu_count(),
      "platform": platform.platform(),
      "python": sys.version.split()[0],
      "jax": jax.__version__,
  }


def differences(a: Any, b: Any, where: str = "") -> list[str]:
  """Where two JSON-like values differ: ``path: a vs b`` for each differing leaf, keys in
  sorted order (values shown as JSON, cut to 60 characters)."""
  if isinstance(a, dict) and isinstance(b, dict):
    out = []
    for k in sorted(set(a) | set(b)):
      out += differences(a.get(k), b.get(k), f"{where}.{k}" if where else str(k))
    return out
  return [] if a == b else [f"{where}: {json.dumps(a)[:60]} vs {json.dumps(b)[:60]}"]


def _command_line() -> str:
  """The command as typed (``python -m experiments.x ...``), without the interpreter's path."""
  argv = list(getattr(sys, "orig_argv", sys.argv))
  return " ".join(["python"] + argv[1:])


def utc_now() -> str:
  return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


# The commit whose code this process imported: a long run writes its results at its end,
# when the checkout may have moved on (a commit made while it ran).
_COMMIT_AT_IMPORT = None if os.environ.get("DLOM_JAX_COMMIT") else git_commit()


def provenance(command: str | None = None, with_device: bool = True) -> dict[str, Any]:
  """Command, commit, device and date to store beside every result. The commit is the one
  the process started from; where the checkout has changed since, ``commit_at_write``
  names what it is at the write. ``with_device`` False leaves the device (and so JAX's
  backend, which on a GPU would take its memory) out: for a process that runs none."""
  import mujoco

  now = git_commit()
  started = now if os.environ.get("DLOM_JAX_COMMIT") else (_COMMIT_AT_IMPORT or now)
  return {
      "command": command or _command_line(),
      "commit": started,
      **({"commit_at_write": now} if now != started else {}),
      "date": utc_now(),
      **({"device": device_info()} if with_device else {}),
      "mujoco": mujoco.__version__,
  }


def display_path(path: str | os.PathLike) -> str:
  """``path`` relative to the working directory when it lies inside it, so that results
  name a run's inputs as the repository does, not as one machine's file system."""
  path = Path(path)
  try:
    return str(path.resolve().relative_to(Path.cwd().resolve()))
  except ValueError:
    return str(path)


def _umask_mode(mode: int = 0o666) -> int:
  umask = os.umask(0)
  os.umask(umask)
  return mode & ~umask


def publish(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
  """Gives a finished temporary file normal permissions and renames it into place.

  (``mkstemp`` creates files readable by their owner only.)
  """
  os.chmod(tmp, _umask_mode())
  os.replace(tmp, path)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, mode: str = "w"):
  """Opens a temporary file beside ``path``; on success it is synced and renamed into place.

  A crash or an exception never leaves half a file at ``path``; the temporary is removed.
  """
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
  try:
    with os.fdopen(fd, mode) as f:
      yield f
      f.flush()
      os.fsync(f.fileno())
    publish(tmp, path)
  except BaseException:
    Path(tmp).unlink(missing_ok=True)
    raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
  """Writes via a temporary file and rename, so a crash never leaves half a file."""
  with atomic_file(path) as f:
    f.write(text)


def save_figure(fig, path: str | os.PathLike, dpi: int = 110) -> None:
  """Saves a matplotlib figure as PNG atomically and closes it. The PNG's ``Description``
  text holds the :func:`provenance` (JSON) of the run that drew it, so a figure copied
  away from its results still names its command, commit, device and date."""
  import matplotlib.pyplot as plt

  meta = {"Software": "dlom_jax", "Description": json.dumps(provenance(), default=str)}
  with atomic_file(path, "wb") as f:
    fig.savefig(f, format="png", dpi=dpi, metadata=meta)
  plt.close(fig)


def call_times_ms(fn, *args, calls: int, budget_s: float | None = None,
                  min_calls: int = 5) -> list[float]:
  """Wall times (ms) of ``calls`` calls of ``fn(*args)``, each to ``block_until_ready``.

  The first (compiling) call is not timed. With ``budget_s`` it stops early once that
  much time has passed and at least ``min_calls`` were timed.
  """
  import time

  import jax

  jax.block_until_ready(fn(*args))
  t_end = None if budget_s is None else time.perf_counter() + budget_s
  times = []
  while len(times) < calls and (t_end is None or len(times) < min_calls
                                or time.perf_counter() < t_end):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append((time.perf_counter() - t0) * 1e3)
  return times


def map_padded(fn, arrays, batch: int):
  """``fn`` over rows of ``arrays`` (numpy, same length) in batches of exactly ``batch``.

  The last batch is padded with copies of its first row, so a jitted ``fn`` compiles
  once; the padding's outputs are dropped. Returns the concatenated numpy outputs.
  """
  import jax.numpy as jnp
  import numpy as np

  n = len(arrays[0])
  out = []
  for start in range(0, n, batch):
    idx = np.arange(start, min(start + batch, n))
    count = len(idx)
    idx = np.concatenate([idx, np.full(batch - count, idx[0])])
    out.append(np.asarray(fn(*(jnp.asarray(a[idx]) for a in arrays)))[:count])
  return np.concatenate(out)


def read_json(path: str | os.PathLike, is_kind: Callable[[Any], bool] | None = None,
              kind: str = "") -> Any:
  """A JSON file's contents, or a ValueError that names the file and what is wrong:
  unreadable, not JSON, or (``is_kind`` False) not ``kind``."""
  try:
    results = json.loads(Path(path).read_text())
  except (OSError, ValueError) as e:  # ValueError: not UTF-8 or not JSON
    raise ValueError(f"{path}: cannot read it as JSON ({e})") from None
  if is_kind is not None and not is_kind(results):
    raise ValueError(f"{path}: not {kind}")
  return results


def run_record_differences(path: str | os.PathLike, record: dict, resuming: bool) -> list[str]:
  """What a run must keep across its resumes (``record``, JSON-able, as stored) against
  the record at ``path``: for a resumed run whose directory holds one, where the two
  differ ([] if they match; a ValueError names an unreadable file); otherwise ``record``
  is written there (a fresh run, or a directory from before the record)."""
  if resuming and Path(path).exists():
    return differences(read_json(path), record)
  atomic_write_text(path, json.dumps(record, indent=1) + "\n")
  return []


def write_json(path: str | os.PathLike, obj: Any) -> None:
  atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(x: Any) -> Any:
  import numpy as np

  if isinstance(x, np.generic):
    return x.item()
  if isinstance(x, np.ndarray):
    return x.tolist()
  raise TypeError(f"not JSON serialisable: {type(x)}")
