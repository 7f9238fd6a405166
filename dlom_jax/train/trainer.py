"""One training loop for every model: optax Adam, orbax checkpoints, exact resume.

A model plugs in through a pure ``loss_fn(params, batch, key) -> scalar`` and its
initial ``params``; the data are dicts of arrays with a leading sample axis. The loop
is ``jit``-compiled ``lax.scan`` chunks of steps with the train state donated. Batch
indices and noise for step s come from ``fold_in(key, s)``, so a run that is
interrupted and resumed from its last checkpoint takes exactly the same steps as one
that was not.

A work directory holds::

    card.json            what rebuilds the model (its config and normalisation)
    train.json           the training config a resumed run must share
    checkpoints/latest/  the whole train state at the last two evaluations (for resuming)
    checkpoints/best/    the parameters with the lowest validation loss so far, and the
                         previous best
    checkpoints/*_sha256.json  the SHA-256 of each kept step's files, written after it
    metrics.jsonl        one line per evaluation: step, losses, learning rate, time
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from pathlib import Path
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import struct

from dlom_jax.config import TrainConfig
from dlom_jax.utils import atomic_write_text, differences, run_record_differences

LossFn = Callable[[Any, dict, jax.Array], jax.Array]
CARD = "card.json"
TRAIN = "train.json"
# A card's key listing the (dotted) paths of its own entries that say how a model is run or
# evaluated, not what it is: left out when a directory's card is compared on reuse.
NOT_COMPARED = "not_compared"
METRICS = "metrics.jsonl"
# The SHA-256 of each kept checkpoint step's files (DIGESTS[kind]): orbax stores raw arrays
# with no checksum, so flipped bytes would otherwise load as wrong weights without a word.
# A step the record lacks was saved by a run that died before recording it. Two steps are
# kept of each, so that such a run resumes from the one before (see fit).
DIGESTS = {"latest": "latest_sha256.json", "best": "best_sha256.json"}
BEST_DIGEST = DIGESTS["best"]


class CheckpointError(RuntimeError):
  """A missing, corrupt or mismatched checkpoint."""


@struct.dataclass
class TrainState:
  step: jax.Array  # () int32
  params: Any
  opt_state: Any
  best_val: jax.Array  # () float32, lowest validation loss so far
  best_step: jax.Array  # () int32


@dataclasses.dataclass
class FitResult:
  params: Any  # best parameters by validation loss
  best_val: float
  best_step: int
  state: TrainState  # the final train state
  history: list  # the metrics lines
  resumed_from: Optional[int]  # step restored from a checkpoint, if any
  train_s: float  # wall time spent in this call's training chunks (compile included)
  steps_per_s: float  # training steps per second in this call, after the first chunk


def learning_rate(tc: TrainConfig) -> optax.Schedule:
  """Exponential decay from lr_init at step 0 to lr_final at the last step."""
  return optax.exponential_decay(tc.lr_init, transition_steps=max(tc.steps - 1, 1),
                                 decay_rate=tc.lr_final / tc.lr_init)


def optimizer(tc: TrainConfig) -> optax.GradientTransformation:
  return optax.adam(learning_rate(tc))


def _managers(workdir: Path):
  options = ocp.CheckpointManagerOptions(max_to_keep=2, create=True,
                                         enable_async_checkpointing=False)
  root = Path(workdir).resolve() / "checkpoints"  # orbax wants absolute paths
  return (ocp.CheckpointManager(root / "latest", options=options),
          ocp.CheckpointManager(root / "best", options=options))


def write_card(workdir: Path, card: dict) -> None:
  """Writes the model card, refusing to reuse a directory of a different model."""
  file = workdir / CARD
  card = json.loads(json.dumps(card))  # tuples -> lists, as stored
  if file.exists():
    try:
      old = json.loads(file.read_text())
    except json.JSONDecodeError as e:
      raise CheckpointError(f"{file}: corrupt model card ({e})") from None
    skip = tuple(card.get(NOT_COMPARED, ())) + (NOT_COMPARED,)
    diffs = [d for d in differences(old, card)
             if not any(d.startswith((f"{p}:", f"{p}.")) for p in skip)]
    if diffs:
      raise CheckpointError(
          f"{workdir} holds a checkpoint of a different model or config ({len(diffs)} "
          f"difference(s), first: {diffs[0]}); use another work directory or delete it")
  else:
    atomic_write_text(file, json.dumps(card, indent=1) + "\n")


def _check_train_config(workdir: Path, tc: TrainConfig, resuming: bool) -> None:
  """A resumed run must train as the one it resumes: another learning rate, batch size,
  seed or schedule would splice two runs into one history. ``data_parallel`` may differ
  (the same steps, spread out). A directory from before the record gets it now."""
  from dlom_jax import config as config_lib

  record = config_lib.as_saved(tc)
  record.pop("data_parallel", None)
  try:
    diffs = run_record_differences(workdir / TRAIN, record, resuming)
  except ValueError as e:
    raise CheckpointError(f"corrupt training record: {e}") from None
  if diffs:
    raise CheckpointError(
        f"{workdir} holds a run trained with another training config ({len(diffs)} "
        f"difference(s), first: {diffs[0]}); resume it with the same one, or use another "
        "work directory")


def read_card(workdir: str | Path) -> dict:
  file = Path(workdir) / CARD
  if not file.exists():
    raise CheckpointError(f"{workdir}: no {CARD}; not a model directory")
  try:
    return json.loads(file.read_text())
  except json.JSONDecodeError as e:
    raise CheckpointError(f"{file}: corrupt model card ({e})") from None


def checkpoint_digest(step_dir: Path) -> str:
  """SHA-256 over the relative paths and contents of every file of one checkpoint step."""
  h = hashlib.sha256()
  for f in sorted(p for p in Path(step_dir).rglob("*") if p.is_file()):
    h.update(f.relative_to(step_dir).as_posix().encode() + b"\0")
    h.update(hashlib.sha256(f.read_bytes()).digest())
  return h.hexdigest()


def _recorded_digests(root: Path, kind: str) -> dict[int, str] | None:
  """{step: SHA-256} of ``kind``'s recorded steps; None for a directory without the record
  (written before it existed), whose steps are read unchecked."""
  file = root / DIGESTS[kind]
  if not file.exists():
    return None
  try:
    record = json.loads(file.read_text())
    steps = record.get("steps", {str(record["step"]): record["sha256"]})  # one-step records
    return {int(k): str(v) for k, v in steps.items()}
  except (ValueError, KeyError, TypeError, AttributeError) as e:
    raise CheckpointError(f"{file}: corrupt checkpoint digest ({type(e).__name__}: {e})") from None


def write_digest(workdir: str | Path, kind: str, step: int) -> None:
  """Records the digest of ``workdir``'s ``kind`` checkpoint of ``step`` beside those of
  the other steps still kept. ``step`` and ``sha256`` name the newest."""
  root = Path(workdir) / "checkpoints"
  kept = {int(p.name) for p in (root / kind).iterdir() if p.name.isdigit()}
  try:
    steps = {k: v for k, v in (_recorded_digests(root, kind) or {}).items() if k in kept}
  except CheckpointError:
    steps = {}  # rewritten from the files below
  steps[int(step)] = checkpoint_digest(root / kind / str(step))
  atomic_write_text(root / DIGESTS[kind], json.dumps(
      {"step": int(step), "sha256": steps[int(step)],
       "steps": {str(k): steps[k] for k in sorted(steps)}}) + "\n")


def _check_digest(path: Path, step: int) -> None:
  """Refuses a checkpoint step whose files differ from what training wrote, or that
  training never recorded. ``path`` is checkpoints/<kind>."""
  recorded = _recorded_digests(path.parent, path.name)
  if recorded is None:
    return
  if step not in recorded:
    raise CheckpointError(f"{path}: the {path.name} checkpoint of step {step} is not in "
                          f"{path.parent / DIGESTS[path.name]} (which records steps "
                          f"{sorted(recorded)}); the run was interrupted while saving it "
                          "(resume it) or the files were mixed")
  got = checkpoint_digest(path / str(step))
  if got != recorded[step]:
    raise CheckpointError(f"{path}: the files of the {path.name} checkpoint of step {step} "
                          f"have changed since training wrote them (SHA-256 {got[:12]}..., "
                          f"recorded {recorded[step][:12]}...); it is corrupt")


def _resume_step(manager, path: Path) -> int | None:
  """The newest kept step whose digest was recorded: a newer one was saved by a run that
  died before recording it, and deterministic replay rewrites it."""
  steps = sorted(manager.all_steps(), reverse=True)
  recorded = _recorded_digests(path.parent, path.name)
  if recorded is None:
    return steps[0] if steps else None
  done = [s for s in steps if s in recorded]
  if steps and not done:
    raise CheckpointError(f"{path}: none of the kept steps {steps} is in "
                          f"{path.parent / DIGESTS[path.name]}; the files were mixed")
  return done[0] if done else None


def _restore(manager, abstract: Any, what: str, path: Path, step: int | None = None) -> Any:
  """Restores ``step`` (default: the newest) of ``manager``, checked against its digest."""
  step = manager.latest_step() if step is None else step
  if step is None:
    raise CheckpointError(f"{path}: no {what} checkpoint")
  if step not in manager.all_steps():
    raise CheckpointError(f"{path}: no {what} checkpoint of step {step} (kept: "
                          f"{sorted(manager.all_steps())}); the files were mixed")
  _check_digest(path, step)
  try:
    return manager.restore(step, args=ocp.args.StandardRestore(abstract))
  except Exception as e:  # orbax raises many types for damaged files
    raise CheckpointError(f"{path}: cannot restore the {what} checkpoint of step {step} "
                          f"({type(e).__name__}: {str(e)[:300]}); it is corrupt or from "
                          "another model") from None


def _save(manager, workdir: Path, kind: str, step: int, item: Any) -> None:
  """Saves ``item`` as ``kind``'s ``step`` and records its digest. A step already kept was
  saved by the interrupted run this one replays: it is written again, not trusted."""
  if step in manager.all_steps():
    manager.delete(step)
  manager.save(step, args=ocp.args.StandardSave(item), force=True)
  manager.wait_until_finished()
  write_digest(workdir, kind, step)


def restore_best(workdir: str | Path, abstract_params: Any) -> Any:
  """The best parameters saved in ``workdir``, shaped like ``abstract_params``."""
  workdir = Path(workdir)
  path = workdir / "checkpoints" / "best"
  if not path.is_dir():  # refused before the managers, which would create it (and latest)
    raise CheckpointError(f"{path}: no best checkpoint (the run never finished an evaluation)")
  _, best = _managers(workdir)
  params = _restore(best, abstract_params, "best", path)
  _check_tree(params, abstract_params, workdir)
  return params


def load_model(workdir: str | Path, from_card: Callable[[dict], Any],
               kind: str | None = None) -> tuple[Any, Any]:
  """(model, best params) from a model directory alone: ``from_card`` rebuilds the model
  from its card.json, whose ``init(key)`` gives the parameters' structure. A card of
  another ``kind`` (``representation``, ``dynamics``) raises CheckpointError."""
  card = read_card(workdir)
  if kind is not None and card.get("kind") != kind:
    raise CheckpointError(f"{workdir}: holds a {card.get('kind')!r} model "
                          f"({card.get('name')!r}), not a {kind} model")
  try:
    model = from_card(card)
  except (KeyError, TypeError, ValueError) as e:
    raise CheckpointError(f"{workdir}: its {CARD} does not describe a model this version "
                          f"builds ({type(e).__name__}: {e})") from None
  # The structure alone: an eager init compiles each of its ops apart (~10 s for
  # EA-PE-GAT on a CPU), and its values would be overwritten. The sharding is where an
  # eager init would have put them: without one orbax restores onto the devices that
  # saved the checkpoint, which a GPU-trained model's CPU user does not have.
  where = jnp.zeros(()).sharding
  abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype,
                                                                   sharding=where),
                                    jax.eval_shape(model.init, jax.random.PRNGKey(0)))
  return model, restore_best(workdir, abstract)


def _check_tree(restored: Any, expected: Any, where: Path) -> None:
  a = jax.tree_util.tree_map(lambda x: tuple(np.shape(x)), restored)
  b = jax.tree_util.tree_map(lambda x: tuple(np.shape(x)), expected)
  if jax.tree_util.tree_structure(a) != jax.tree_util.tree_structure(b) or a != b:
    raise CheckpointError(f"{where}: checkpoint parameters do not match the model's "
                          "structure or shapes")


def _read_history(workdir: Path, upto: int) -> list:
  file = workdir / METRICS
  if not file.exists():
    return []
  lines = [json.loads(l) for l in file.read_text().splitlines() if l.strip()]
  return [l for l in lines if l["step"] <= upto]


def _write_history(workdir: Path, history: list) -> None:
  atomic_write_text(workdir / METRICS, "".join(json.dumps(h) + "\n" for h in history))


def _n_samples(data: dict) -> int:
  sizes = {k: int(v.shape[0]) for k, v in data.items()}
  if len(set(sizes.values())) != 1:
    raise ValueError(f"data arrays disagree on the number of samples: {sizes}")
  return next(iter(sizes.values()))


def make_eval(loss_fn: LossFn, batch_size: int = 1024) -> Callable[[Any, dict], jax.Array]:
  """``(params, data) -> mean loss`` over all samples: full batches under ``lax.map`` and
  the remainder as one smaller batch, each weighted by its size (``loss_fn`` is a mean)."""

  def evaluate(params, data):
    n = _n_samples(data)
    n_full, rem = divmod(n, batch_size)
    key = jax.random.PRNGKey(12345)
    total = jnp.zeros(())
    if n_full:
      full = jax.tree_util.tree_map(
          lambda a: a[:n_full * batch_size].reshape((n_full, batch_size) + a.shape[1:]), data)
      keys = jax.random.split(key, n_full)
      total = total + batch_size * jnp.sum(
          jax.lax.map(lambda b: loss_fn(params, b[0], b[1]), (full, keys)))
    if rem:
      tail = jax.tree_util.tree_map(lambda a: a[n_full * batch_size:], data)
      total = total + rem * loss_fn(params, tail, jax.random.fold_in(key, n_full))
    return total / n

  return jax.jit(evaluate)


def _data_parallel_sharding(tc: TrainConfig, devices: Optional[list] = None):
  """The batch's sharding over ``devices`` (default: all local devices), or None (one
  device, or not asked for)."""
  devices = jax.local_devices() if devices is None else list(devices)
  if not tc.data_parallel or len(devices) < 2:
    return None
  if tc.batch_size % len(devices):
    raise ValueError(f"train.batch_size={tc.batch_size} must be a multiple of the "
                     f"{len(devices)} local devices for data parallelism")
  mesh = jax.sharding.Mesh(np.asarray(devices), ("batch",))
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))


def initial_state(params: Any, tc: TrainConfig) -> TrainState:
  """Step 0 of training ``params`` with the optimizer of ``tc``."""
  return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                    opt_state=optimizer(tc).init(params),
                    best_val=jnp.asarray(jnp.inf, jnp.float32),
                    best_step=jnp.asarray(-1, jnp.int32))


def train_chunk_program(loss_fn: LossFn, tc: TrainConfig, n_train: int,
                        devices: Optional[list] = None) -> Callable:
  """``jit((state, data, n) -> (state, mean loss))``: n (static) training steps in ``lax.scan``.

  ``data`` holds ``n_train`` samples (leading axis); step s draws its batch of
  ``tc.batch_size`` and its noise from ``fold_in(key, s)``. The state is donated. With
  ``tc.data_parallel`` the batch is split over ``devices`` (default: all local devices).
  """
  opt = optimizer(tc)
  k_batch, k_noise = jax.random.split(jax.random.PRNGKey(tc.seed))
  batch_sharding = _data_parallel_sharding(tc, devices)

  def one_step(state: TrainState, data: dict):
    idx = jax.random.randint(jax.random.fold_in(k_batch, state.step), (tc.batch_size,), 0,
                             n_train)
    batch = jax.tree_util.tree_map(lambda a: a[idx], data)
    if batch_sharding is not None:
      # Each device takes a slice of the batch; XLA sums the gradients across them.
      batch = jax.lax.with_sharding_constraint(batch, batch_sharding)
    loss, grads = jax.value_and_grad(loss_fn)(state.params, batch,
                                              jax.random.fold_in(k_noise, state.step))
    updates, opt_state = opt.update(grads, state.opt_state, state.params)
    return state.replace(step=state.step + 1, params=optax.apply_updates(state.params, updates),
                         opt_state=opt_state), loss

  def chunk(state, data, n):
    state, losses = jax.lax.scan(lambda s, _: one_step(s, data), state, None, length=n)
    return state, jnp.mean(losses)

  return jax.jit(chunk, static_argnums=2, donate_argnums=0)


def fit(loss_fn: LossFn, params: Any, train_data: dict, val_data: dict, tc: TrainConfig,
        workdir: str | Path, *, card: dict, progress: bool = True,
        stop_after_evals: Optional[int] = None, desc: str = "train",
        val_loss_fn: Optional[LossFn] = None, devices: Optional[list] = None) -> FitResult:
  """Trains ``params`` on ``loss_fn``, resuming from ``workdir`` if it holds a checkpoint.

  ``card`` (JSON-able) is stored beside the checkpoints and must match on resume.
  ``val_loss_fn`` (default ``loss_fn``) scores the validation set, e.g. without the
  training noise. ``stop_after_evals`` stops after that many evaluations (to test
  resuming). ``devices`` (default: all local devices) are those ``tc.data_parallel``
  splits the batch over.
  """
  workdir = Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  write_card(workdir, card)
  state = initial_state(params, tc)
  latest, best = _managers(workdir)
  resumed_from = None
  best_params = params
  _check_train_config(workdir, tc, resuming=latest.latest_step() is not None)
  resume_step = _resume_step(latest, workdir / "checkpoints" / "latest")
  if resume_step is not None:
    state = _restore(latest, state, "latest", workdir / "checkpoints" / "latest", resume_step)
    _check_tree(state.params, params, workdir)
    resumed_from = int(state.step)
    if int(state.best_step) >= 0:
      best_params = _restore(best, params, "best", workdir / "checkpoints" / "best",
                             int(state.best_step))
  history = _read_history(workdir, int(state.step))
  # Donation needs every leaf in its own buffer; fresh optimizer states can share one.
  state = jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), state)

  n_train = _n_samples(train_data)
  train_data = jax.tree_util.tree_map(jnp.asarray, train_data)
  n_val = _n_samples(val_data)
  if n_val < 1:
    raise ValueError(f"{workdir}: the validation split is empty (0 samples); the best "
                     "checkpoint is chosen on it: give data.split a validation fraction")
  pick = np.random.default_rng(tc.seed).permutation(n_val)[:min(tc.val_samples, n_val)]
  val_data = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)[np.sort(pick)]),
                                    val_data)
  evaluate = make_eval(val_loss_fn or loss_fn)
  schedule = learning_rate(tc)
  train_chunk = train_chunk_program(loss_fn, tc, n_train, devices)

  from tqdm.auto import tqdm

  bar = tqdm(total=tc.steps, initial=int(state.step), disable=not progress, desc=desc,
             unit="step", dynamic_ncols=True)
  t_start = time.perf_counter()
  t_first = None
  steps_first = int(state.step)
  evals = 0
  while int(state.step) < tc.steps:
    step = int(state.step)
    n = min(tc.eval_every - step % tc.eval_every, tc.steps - step)
    state, train_loss = train_chunk(state, train_data, n)
    val = float(evaluate(state.params, val_data))
    if t_first is None:
      t_first, steps_first = time.perf_counter(), int(state.step)
    if not math.isfinite(val) or not math.isfinite(float(train_loss)):
      raise FloatingPointError(f"{desc}: loss became {float(train_loss)} (train), {val} (val) "
                               f"at step {int(state.step)}; lower the learning rate")
    history.append({"step": int(state.step), "train_loss": float(train_loss), "val_loss": val,
                    "lr": float(schedule(int(state.step) - 1)),
                    "elapsed_s": time.perf_counter() - t_start})
    # Metrics, then best, then latest, each checkpoint followed by its digest. A crash
    # anywhere in between resumes from the newest recorded latest step, whose best step is
    # still kept (two are), and replays this evaluation; resuming drops metrics lines past
    # the restored step.
    _write_history(workdir, history)
    if val < float(state.best_val):
      state = state.replace(best_val=jnp.asarray(val, jnp.float32),
                            best_step=jnp.array(state.step, jnp.int32, copy=True))
      best_params = jax.tree_util.tree_map(jnp.copy, state.params)
      _save(best, workdir, "best", int(state.step), best_params)
    _save(latest, workdir, "latest", int(state.step), state)
    bar.update(n)
    bar.set_postfix(train=f"{float(train_loss):.3g}", val=f"{val:.3g}")
    evals += 1
    if stop_after_evals is not None and evals >= stop_after_evals:
      break
  bar.close()
  latest.wait_until_finished()
  best.wait_until_finished()
  t_end = time.perf_counter()
  rate = ((int(state.step) - steps_first) / (t_end - t_first)
          if t_first is not None and t_end > t_first and int(state.step) > steps_first else
          float("nan"))
  return FitResult(params=best_params, best_val=float(state.best_val),
                   best_step=int(state.best_step), state=state, history=history,
                   resumed_from=resumed_from, train_s=t_end - t_start, steps_per_s=rate)
