"""Pieces every pre-training method shares: `Method`, the base of every method (its settings bound
once), the backbone from config, optimisers and schedules (optax), batch validation and the data
source switch (synthetic / records). The train state (`TrainState`, `ApplyFn`) lives in
`vipro_jax.train.state`.
"""

from __future__ import annotations

import functools
import itertools
import os
from typing import Any, Iterator

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from vipro_jax import config_guard, deprecation
from vipro_jax.models import get_model
from vipro_jax.train import state as _state

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}


def compute_dtype(config) -> Any:
  """The compute dtype named by ``config.model.dtype``.

  Args:
    config: a method config.

  Returns:
    ``jnp.float32``, ``jnp.bfloat16`` or ``jnp.float16``; ValueError for other names.
  """
  name = config.model.get("dtype", "float32")
  if name not in _DTYPES:
    raise ValueError(f"config.model.dtype={name!r}: expected one of {sorted(_DTYPES)}")
  return _DTYPES[name]


def backbone_kwargs(config) -> dict:
  """Keyword arguments of `get_model(config.model.arch, ...)` for the backbone (no head).

  Args:
    config: a method config (``config.model``).

  Returns:
    The kwargs dict (no dtype).
  """
  arch = config.model.arch
  kw: dict[str, Any] = {}
  if arch.startswith("resnet"):
    kw["width"] = int(config.model.get("width", 64))
    kw["zero_init_last_bn"] = bool(config.model.get("zero_init_last_bn", False))
  elif arch.startswith("vit"):
    kw["img_size"] = int(config.aug.out_size)
    if config.model.get("patch_size", None):
      kw["patch_size"] = int(config.model.patch_size)
    if config.model.get("depth", None):  # fewer blocks than the arch's (tiny configs)
      kw["depth"] = int(config.model.depth)
    for k in ("global_pool", "pos_embed_init", "freeze_pos_embed"):
      if k in config.model:
        kw[k] = config.model[k]
  return kw


def make_backbone(config):
  """The backbone module of ``config.model``.

  Args:
    config: a method config.

  Returns:
    ``(module, model_kwargs)``; the export stores model_kwargs without dtype.
  """
  kw = backbone_kwargs(config)
  return get_model(config.model.arch, dtype=compute_dtype(config), **kw), kw


def init_variables(net, rng: jax.Array, *args, **kwargs) -> dict:
  """``net.init(rng, *args, **kwargs)`` compiled as one XLA program.

  Run eagerly, a ResNet's init dispatches hundreds of small ops, each compiled on its own (about
  45 s of a tiny MoCo-v3 run's start on 2 CPU cores); one jit compiles once. Keyword arguments
  are static (``train=True``); positional ones are traced arrays.

  Args:
    net: the Flax module.
    rng: the init PRNG key.
    *args: the example inputs (arrays).
    **kwargs: static keyword arguments of ``net.__call__``.

  Returns:
    The variables dict.
  """
  return jax.jit(lambda r, *a: net.init(r, *a, **kwargs))(rng, *args)


def weight_decay_mask(params) -> Any:
  """True on tensors with ndim > 1 (conv/linear kernels): no decay and no LARS trust ratio on
  biases and BatchNorm/LayerNorm parameters (MoCo-v3 `exclude_bias_and_bn`, MAE's param groups).

  Args:
    params: a parameter pytree.

  Returns:
    A pytree of bools of the same structure.
  """
  return jax.tree_util.tree_map(lambda p: p.ndim > 1, params)


def learning_rate(config) -> float:
  """The peak learning rate: ``base_lr x batch_size / lr_batch_divisor`` (divisor 0: as is).

  Args:
    config: a method config (``config.optim``, ``config.batch_size``).

  Returns:
    The learning rate.
  """
  o = config.optim
  div = o.get("lr_batch_divisor", 256)
  return float(o.base_lr) * (config.batch_size / div if div else 1.0)


def make_schedule(config) -> optax.Schedule:
  """Linear warm-up from 0 to the peak lr, then half-cosine to 0 (MoCo-v3 / MAE
  `adjust_learning_rate`); ``optim.schedule="constant"`` holds the peak after the warm-up.

  Args:
    config: a method config (``num_steps``, ``optim``).

  Returns:
    An optax schedule of the step.
  """
  lr = learning_rate(config)
  o = config.optim
  warmup = int(o.get("warmup_steps", 0))
  if o.get("schedule", "cosine") == "constant":
    if warmup:
      return optax.join_schedules(
        [optax.linear_schedule(0.0, lr, warmup), optax.constant_schedule(lr)], [warmup]
      )
    return optax.constant_schedule(lr)
  if warmup >= config.num_steps:
    raise ValueError(
      f"config.optim.warmup_steps={warmup} must be < config.num_steps={config.num_steps}"
    )
  return optax.warmup_cosine_decay_schedule(0.0, lr, warmup, config.num_steps, 0.0)


def make_optimizer(config, params=None) -> optax.GradientTransformation:
  """The optax transformation of config.optim.

  Built once per `Method` (it is `TrainState.tx`, a static field of the state: one object for the
  method's whole run, so the jitted step sees one state structure).

  Args:
    config: a method config (``optim``, and the schedule's keys).
    params: a parameter pytree for the weight-decay mask; None (the default): the mask is
      `weight_decay_mask` applied by optax to the parameters it is given (the same mask).

  Returns:
    The optax ``GradientTransformation``.
  """
  return _build_optimizer(config, params)


def _build_optimizer(config, params) -> optax.GradientTransformation:
  o = config.optim
  sched = make_schedule(config)
  mask = weight_decay_mask if params is None else weight_decay_mask(params)
  name = o.name
  if name == "lars":
    # optax.lars = decayed weights -> trust ratio -> lr -> momentum (PyTorch MoCo-v3 applies the
    # momentum before the lr; identical up to the lr changing between steps).
    return optax.lars(
      sched,
      weight_decay=o.weight_decay,
      weight_decay_mask=mask,
      trust_coefficient=o.get("trust_coefficient", 0.001),
      trust_ratio_mask=mask,
      momentum=o.get("momentum", 0.9),
    )
  if name == "sgd":
    return optax.chain(
      optax.add_decayed_weights(o.weight_decay, mask),
      optax.sgd(sched, momentum=o.get("momentum", 0.9)),
    )
  if name == "adamw":
    return optax.adamw(
      sched, b1=o.get("b1", 0.9), b2=o.get("b2", 0.999), weight_decay=o.weight_decay, mask=mask
    )
  if name == "adam":
    return optax.adam(sched, b1=o.get("b1", 0.9), b2=o.get("b2", 0.999))
  raise ValueError(f"config.optim.name={name!r}: expected lars|sgd|adamw|adam")


# ------------------------------------------------------------------------------------ validation
def check_array(
  batch: dict, key: str, *, ndim: int | None = None, dtype=None, shape=None, where: str = "batch"
) -> np.ndarray:
  """Raise ValueError naming `key` when it is missing or has the wrong rank/dtype/shape.

  Args:
    batch: the batch.
    key: the array's key.
    ndim: expected rank.
    dtype: expected dtype, ``"int"`` / ``"float"`` for any of the kind, or a tuple of them.
    shape: expected shape; None entries are free.
    where: names the batch in the error.

  Returns:
    ``batch[key]`` as a numpy array.
  """
  if key not in batch:
    raise ValueError(f"{where}: missing key {key!r} (has {sorted(batch)})")
  x = batch[key]
  if ndim is not None and np.ndim(x) != ndim:
    raise ValueError(f"{where}[{key!r}] must have {ndim} dims, got shape {np.shape(x)}")
  if dtype is not None:
    kinds = dtype if isinstance(dtype, tuple) else (dtype,)
    if not any(
      np.dtype(x.dtype) == np.dtype(d)
      or (d == "int" and np.issubdtype(x.dtype, np.integer))
      or (d == "float" and np.issubdtype(x.dtype, np.floating))
      for d in kinds
    ):
      names = [d if isinstance(d, str) else np.dtype(d).name for d in kinds]
      raise ValueError(f"{where}[{key!r}] must have dtype {' or '.join(names)}, got {x.dtype}")
  if shape is not None:
    got = np.shape(x)
    if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got)):
      want = "[" + ", ".join("?" if s is None else str(s) for s in shape) + "]"
      raise ValueError(f"{where}[{key!r}] must have shape {want}, got {list(got)}")
  return x


def check_images(batch: dict, key: str, ndim: int, image_size: int | None, where: str) -> None:
  """Checks ``batch[key]`` is uint8 RGB images of ``ndim`` dims, at least 8 x 8.

  Args:
    batch: the batch.
    key: the image key.
    ndim: expected number of dims (4: [B, H, W, 3], 5: [B, F, H, W, 3]).
    image_size: the configured size (None: do not check the size).
    where: names the batch in the error.

  Returns:
    None; raises ValueError naming the key.
  """
  x = check_array(batch, key, ndim=ndim, dtype=np.uint8, where=where)
  if x.shape[-1] != 3:
    raise ValueError(f"{where}[{key!r}] must be RGB (last axis 3), got shape {x.shape}")
  if image_size is not None and (x.shape[-3] < 8 or x.shape[-2] < 8):
    raise ValueError(f"{where}[{key!r}] images of {x.shape[-3]}x{x.shape[-2]} are too small")


def check_image_hw(batch: dict, key: str, where: str) -> None:
  """The true sizes `image_hw` int[B, 2] of padded frames in `batch[key]`, when present: positive
  and inside the padded array (a crop box is drawn inside them on device).

  Args:
    batch: the batch.
    key: the padded images' key.
    where: names the batch in the error.

  Returns:
    None; raises ValueError naming ``image_hw``.
  """
  if "image_hw" not in batch:
    return
  x = batch[key]
  hw = check_array(batch, "image_hw", dtype="int", shape=(x.shape[0], 2), where=where)
  lim = np.asarray(x.shape[-3:-1])
  if np.any(hw < 8) or np.any(hw > lim):
    raise ValueError(
      f"{where}['image_hw'] must lie in [8, {list(lim)}] (the padded {key!r} size), got "
      f"{np.asarray(hw)[np.any((hw < 8) | (hw > lim), axis=1)][:3].tolist()}"
    )


# ------------------------------------------------------------------------------------------- data
def per_process_batch(config, process_count: int) -> int:
  """This process's share of ``config.batch_size``.

  Args:
    config: a method config.
    process_count: number of JAX processes.

  Returns:
    ``batch_size // process_count``; ValueError when it does not divide.
  """
  if config.batch_size % process_count:
    raise ValueError(
      f"config.batch_size={config.batch_size} not divisible by {process_count} processes"
    )
  return config.batch_size // process_count


def _skip(it: Iterator, n: int) -> Iterator:
  return itertools.islice(it, n, None) if n else it


def make_data(
  config,
  kind: str,
  *,
  start_step: int = 0,
  process_index: int = 0,
  process_count: int = 1,
  num_frames: int | None = None,
) -> Iterator[dict]:
  """Batch iterator for one method: `kind` in {"frames", "clips", "r3m"}.

  synthetic: `vipro_jax.data.synthetic.batches` (seekable, exact on resume);
  records: `vipro_jax.data.{frame,clip,r3m}_loader` over config.data.data_dir, skipped forward to
  `start_step` on resume (the grain pipeline's order is deterministic in the seed).

  Args:
    config: a method config (``data``, ``seed``, ``batch_size``).
    kind: ``"frames"``, ``"clips"`` or ``"r3m"``.
    start_step: first step's batch (resume).
    process_index, process_count: this process's shard of the global batch.
    num_frames: frames per clip (clips / r3m).

  Returns:
    An iterator of host batch dicts of this process's share of ``config.batch_size``.
  """
  d = config.data
  bsz = per_process_batch(config, process_count)
  seed = int(config.seed)
  if d.source == "synthetic":
    from vipro_jax.data import synthetic

    kw = {}
    if num_frames is not None:
      kw["num_frames"] = num_frames
    if "num_classes" in d:
      kw["num_classes"] = int(d.num_classes)
    if "lang_dim" in d:
      kw["lang_dim"] = int(d.lang_dim)
    return synthetic.batches(
      kind,
      bsz,
      int(d.image_size),
      seed=seed,
      start_step=start_step,
      process_index=process_index,
      **kw,
    )
  if d.source != "records":
    raise ValueError(f"config.data.source={d.source!r}: expected 'synthetic' or 'records'")
  if not d.get("data_dir"):
    raise ValueError("config.data.source='records' needs config.data.data_dir")
  if not os.path.isdir(d.data_dir):
    raise ValueError(f"config.data.data_dir={d.data_dir!r} is not a directory")
  from vipro_jax.data import loaders

  common = dict(
    resize_size=d.get("resize_size", None) or None,
    process_index=process_index,
    process_count=process_count,
    num_workers=int(d.get("num_workers", 0)),
    crop=d.get("crop", "random"),
    frame_shape=tuple(d.get("frame_shape", ())) or None,
  )
  if kind == "frames":
    it = loaders.frame_loader(d.data_dir, bsz, int(d.image_size), seed, **common)
  elif kind == "clips":
    it = loaders.clip_loader(
      d.data_dir,
      bsz,
      int(d.image_size),
      int(num_frames),
      seed,
      pseudo_labels=d.get("pseudo_labels", None) or None,
      pseudo_mode=d.get("pseudo_mode", "hard"),
      **common,
    )
  elif kind == "r3m":
    r = config.get("r3m", {})
    it = loaders.r3m_loader(
      d.data_dir,
      bsz,
      int(d.image_size),
      seed,
      num_frames=int(num_frames),
      alpha=float(r.get("alpha", 0.2)),
      min_clip_frames=int(d.get("min_clip_frames", 3)),
      **common,
    )
  else:
    raise ValueError(f"unknown data kind {kind!r}")
  return _skip(it, start_step)


# ------------------------------------------------------------------------------- epochs -> steps
def dataset_size(data_dir: str, unit: str) -> int:
  """Examples in a built dataset, from its manifest.json: unit "frames" (every stored frame) or
  "clips" (records). Image folders: one frame per record.

  Args:
    data_dir: a built dataset.
    unit: ``"frames"`` or ``"clips"``.

  Returns:
    The count.
  """
  from vipro_jax.data import records as rec

  m = rec.load_manifest(data_dir)
  c = m.get("counts", {})
  if m.get("format") == rec.FORMAT_IMAGEFOLDER:
    n = c.get("records_written")
  elif unit in ("frames", "clips"):
    n = c.get(f"{unit}_written")
  else:
    raise ValueError(f"dataset_size: unit={unit!r}, expected 'frames' or 'clips'")
  if n is None:
    n = sum(int(s.get("num_records" if unit == "clips" else "num_frames", 0)) for s in m["shards"])
  if int(n) <= 0:
    raise ValueError(f"{data_dir}/manifest.json counts no {unit} ({c})")
  return int(n)


def resolve_epochs(config, unit: str):
  """Turn `config.epochs` (and `config.warmup_epochs`) into steps of the data actually built.

  With `config.epochs` > 0 and records data: steps_per_epoch = (examples in
  config.data.data_dir's manifest, in `unit`) // batch_size; num_steps = epochs x steps_per_epoch,
  optim.warmup_steps = warmup_epochs x steps_per_epoch, and data.num_examples records the count.
  Returns a new config (a plain ConfigDict also when given a `config_guard.ReadRecorder`, whose
  reads are recorded); the input is returned unchanged without `epochs` (fixed-step variants) or
  on synthetic data. Setting both `epochs` and `num_steps` on records data is an error.

  Args:
    config: a method config (or a ``ReadRecorder`` of one).
    unit: ``"frames"`` or ``"clips"``, what one epoch counts.

  Returns:
    The resolved config.
  """
  epochs = int(config.get("epochs", 0) or 0)
  base = config.unwrap() if isinstance(config, config_guard.ReadRecorder) else config
  if epochs <= 0:
    return base
  if config.data.get("source") != "records":
    if int(config.num_steps) <= 0:
      raise ValueError(
        f"config.epochs={epochs} counts epochs of a records dataset; with "
        f"config.data.source={config.data.get('source')!r} set config.num_steps"
      )
    return base
  if int(config.num_steps) > 0:
    raise ValueError(
      f"config.epochs={epochs} and config.num_steps={config.num_steps} are both set: the steps "
      "come from the epochs and the build's manifest; to train by steps also set --config.epochs=0"
    )
  if not config.data.get("data_dir"):
    raise ValueError("config.epochs needs config.data.data_dir (the steps come from its manifest)")
  n = dataset_size(config.data.data_dir, unit)
  spe = n // int(config.batch_size)
  if spe < 1:
    raise ValueError(
      f"{config.data.data_dir}: {n} {unit} is less than one batch of {config.batch_size}"
    )
  warmup_epochs = int(config.get("warmup_epochs", 0) or 0)
  c = base.copy_and_resolve_references()
  with c.unlocked():
    c.num_steps = epochs * spe
    c.optim.warmup_steps = warmup_epochs * spe
    c.data.num_examples = n
  return c


# --------------------------------------------------------------------------------------- schedule
def mocov3_momentum(step, total_steps: int, base: float = 0.99):
  """MoCo-v3 `adjust_moco_momentum`: m = 1 - (1 - m0) * (1 + cos(pi * step / total)) / 2.

  Args:
    step: the current step (may be traced).
    total_steps: the run's length.
    base: m0.

  Returns:
    The float32 momentum (m0 -> 1).
  """
  frac = jnp.asarray(step, jnp.float32) / max(int(total_steps), 1)
  return 1.0 - 0.5 * (1.0 + jnp.cos(jnp.pi * frac)) * (1.0 - base)


def base_config() -> ml_collections.ConfigDict:
  """Keys shared by every method config (the trainer's and ours).

  Read by this module: ``model.{arch, width, dtype ("float32"|"bfloat16"), zero_init_last_bn}``;
  ``optim.{name ("lars"|"sgd"|"adamw"|"adam"), base_lr, lr_batch_divisor (256: lr = base_lr x
  batch / 256; 0: base_lr as is), warmup_steps, schedule ("cosine"|"constant"), weight_decay,
  momentum, b1, b2, trust_coefficient}``; ``data.{source ("synthetic"|"records"), data_dir,
  image_size, resize_size, num_workers, crop ("none": whole frames + "image_hw", crops on device |
  "random" | "center"), frame_shape}``.

  Returns:
    A fresh ``ml_collections.ConfigDict``.
  """
  c = ml_collections.ConfigDict()
  c.method = ""
  c.seed = 0
  c.batch_size = 32
  c.num_steps = 100
  c.log_every = 10
  c.checkpoint_every = 1000
  c.keep_checkpoints = 2
  c.model = ml_collections.ConfigDict(
    dict(arch="resnet18", width=64, dtype="float32", zero_init_last_bn=False)
  )
  # crop "none": the loader hands whole frames (short side resize_size, or image_size when 0),
  # padded to frame_shape (() = (short side, ceil(short side x 16/9))) with their true size; the
  # RandomResizedCrop box is then drawn over the whole frame on device (vipro_jax.augment).
  c.data = ml_collections.ConfigDict(
    dict(
      source="synthetic",
      data_dir="",
      image_size=64,
      resize_size=0,
      num_workers=0,
      crop="none",
      frame_shape=(),
    )
  )
  c.aug = ml_collections.ConfigDict(dict(out_size=224, crop_scale=(0.2, 1.0)))
  c.optim = ml_collections.ConfigDict(
    dict(
      name="sgd",
      base_lr=0.1,
      lr_batch_divisor=256,
      warmup_steps=0,
      schedule="cosine",
      weight_decay=0.0,
      momentum=0.9,
      b1=0.9,
      b2=0.999,
      trust_coefficient=0.001,
    )
  )
  return c


# ----------------------------------------------------------------------------------------- Method
class Method:
  """A pre-training method with its settings bound: ``Method(config)`` reads the config once.

  What the training loop runs (the contract is in `vipro_jax.train.loop.train`):

  * ``init(rng, example_batch) -> TrainState``;
  * ``train_step(state, batch) -> (state, metrics)``: a function of arrays and pytrees only, every
    setting bound at construction (jit it as it is: no config argument, nothing static);
  * ``encoder(state) -> (arch, model_kwargs, variables)``: the frozen encoder to export;
  * ``make_data(*, start_step, process_index, process_count)`` and ``validate(batch)``: host-side,
    over the config the method was built from;
  * the class method ``resolve_config(config)``, run before the method is built (epochs -> steps).

  This base binds the keys every method shares: the backbone (``model``), its compute dtype, the
  augmentation's ``aug.out_size`` / ``aug.crop_scale``, the learning-rate schedule and the optax
  transformation (``optim``, ``num_steps``, ``batch_size``). A subclass reads its own section in
  its ``__init__`` (raising ValueError on values it cannot use) and sets ``data_kind`` (what
  :func:`make_data` builds), ``num_frames`` (frames per example of clip data) and ``epoch_unit``
  (what ``config.epochs`` counts; None: the method trains by steps only).

  Attributes:
    config: the config it was built from (read by ``make_data`` and ``validate`` only).
    arch, model_kwargs, backbone: ``config.model``'s backbone (its kwargs as exported).
    dtype: the compute dtype.
    out_size, crop_scale: the augmentation's output size and crop scale range.
    schedule, tx: the learning-rate schedule and the optimiser (one object per method).
    net: the method's Flax module (set by the subclass).
  """

  data_kind: str = "frames"
  epoch_unit: str | None = "frames"
  num_frames: int | None = None

  def __init__(self, config):
    self.config = config
    self.arch = config.model.arch
    self.backbone, self.model_kwargs = make_backbone(config)
    self.dtype = compute_dtype(config)
    self.out_size = config.aug.out_size
    self.crop_scale = tuple(config.aug.crop_scale)
    self.schedule = make_schedule(config)
    self.tx = make_optimizer(config)

  @classmethod
  def resolve_config(cls, config):
    """The config this method is built from: ``config.epochs`` turned into steps.

    Args:
      config: the run's config (or a ``config_guard.ReadRecorder`` of it).

    Returns:
      :func:`resolve_epochs` over ``epoch_unit``; without one, the plain config as given.
    """
    if cls.epoch_unit is None:
      return config.unwrap() if isinstance(config, config_guard.ReadRecorder) else config
    return resolve_epochs(config, cls.epoch_unit)

  def make_data(self, *, start_step=0, process_index=0, process_count=1) -> Iterator[dict]:
    """This method's batches (:func:`make_data` of ``data_kind``).

    Args:
      start_step: the first step's batch (resume).
      process_index, process_count: this process's shard of the global batch.

    Returns:
      An iterator of host batch dicts.
    """
    extra = {} if self.num_frames is None else {"num_frames": int(self.num_frames)}
    return make_data(
      self.config,
      self.data_kind,
      start_step=start_step,
      process_index=process_index,
      process_count=process_count,
      **extra,
    )

  def validate(self, batch) -> None:
    """Checks one host batch; raises ValueError naming the key and shape that do not match.

    Args:
      batch: one host batch.
    """
    raise NotImplementedError

  def init(self, rng, example_batch) -> _state.TrainState:
    """A fresh train state.

    Args:
      rng: PRNG key of the initialisation.
      example_batch: a host batch (shapes only).

    Returns:
      The `TrainState`.
    """
    raise NotImplementedError

  def train_step(self, state, batch):
    """One optimiser step.

    Args:
      state: the train state.
      batch: the device batch (sharded on ``data``).

    Returns:
      ``(new state, {metric: scalar})``.
    """
    raise NotImplementedError

  @functools.cached_property
  def apply_fn(self) -> _state.ApplyFn:
    """The states' ``apply_fn``: ``self.net`` (the subclass's Flax module) and the backbone it
    holds; one object per method, so every state it makes has one structure (one trace)."""
    return _state.ApplyFn(self.net, self.arch, self.model_kwargs)

  def create_state(self, rng, params, batch_stats=None, extra=None) -> _state.TrainState:
    """``TrainState.create`` with this method's ``apply_fn`` and optimiser.

    Args:
      rng: the state's base key.
      params, batch_stats, extra: as in ``TrainState.create``.

    Returns:
      The state at step 0.
    """
    return _state.TrainState.create(
      apply_fn=self.apply_fn,
      params=params,
      tx=self.tx,
      rng=rng,
      batch_stats=batch_stats,
      extra=extra,
    )

  def encoder(self, state) -> tuple[str, dict, dict]:
    """The encoder to export: the backbone (``params["backbone"]``).

    Args:
      state: a state of this method.

    Returns:
      ``(arch, model_kwargs, {"params", "batch_stats"})``.
    """
    return (
      self.arch,
      dict(self.model_kwargs),
      {"params": state.params["backbone"], "batch_stats": state.batch_stats.get("backbone", {})},
    )


# Moved to vipro_jax.train.state (the loop's default export needs them, below every method).
__getattr__ = deprecation.moved(__name__, _state, ["ApplyFn", "backbone_export"])
