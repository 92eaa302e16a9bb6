"""Reading foreign checkpoint files safely (no code from the file runs unless TorchScript is
allowed) and renaming their tensors into Flax variables (`convert_by_rules`).
"""

from __future__ import annotations

import os
import re
import zipfile
from typing import Any, Callable, Iterable, Mapping

import numpy as np
from flax import traverse_util

from vipro_jax.convert import checkpoint_io
from vipro_jax.convert.checkpoint_io import to_numpy

TORCHSCRIPT_FLAG = "allow_torchscript"


class CheckpointMismatchError(ValueError):
  """A checkpoint's keys or shapes do not match the architecture its spec names."""

  def __init__(
    self,
    where: str,
    missing: Iterable[str] = (),
    unexpected: Iterable[str] = (),
    shape_errors: Iterable[str] = (),
  ):
    self.missing, self.unexpected, self.shape_errors = (
      sorted(missing),
      sorted(unexpected),
      list(shape_errors),
    )
    parts = [f"{where}: the checkpoint does not match the expected architecture."]
    if self.missing:
      parts.append(f"missing keys ({len(self.missing)}): {_short(self.missing)}")
    if self.unexpected:
      parts.append(f"unexpected keys ({len(self.unexpected)}): {_short(self.unexpected)}")
    if self.shape_errors:
      parts.append(f"shape mismatches ({len(self.shape_errors)}): {_short(self.shape_errors)}")
    super().__init__("\n  ".join(parts))


class UnsafeCheckpointError(ValueError):
  """The file can only be read by executing code it contains."""


def _short(items: list[str], n: int = 12) -> str:
  shown = ", ".join(items[:n])
  return shown + (f", ... (+{len(items) - n} more)" if len(items) > n else "")


def is_torchscript_archive(path: str) -> bool:
  """Whether ``path`` is a TorchScript archive (a zip holding ``<name>/constants.pkl``).

  Args:
    path: a file.

  Returns:
    True for a TorchScript archive.
  """
  if not zipfile.is_zipfile(path):
    return False
  with zipfile.ZipFile(path) as z:
    return any(n == "constants.pkl" or n.endswith("/constants.pkl") for n in z.namelist())


def read_checkpoint(path: str, allow_torchscript: bool = False) -> Any:
  """Read ``path`` without executing code from it.

  ``.safetensors`` files go through ``safetensors``, every other file through
  ``torch.load(weights_only=True)`` (both via `vipro_jax.convert.checkpoint_io.read_checkpoint`),
  which only unpickles tensors and plain containers. A TorchScript archive (OpenAI's CLIP ``.pt``)
  can only be read by ``torch.jit.load``, which executes the archive's code: it is refused with
  `UnsafeCheckpointError` unless ``allow_torchscript=True``, and then only its ``state_dict()`` is
  kept.

  Args:
    path: the checkpoint file.
    allow_torchscript: accept a TorchScript archive.

  Returns:
    The file's top-level object.
  """
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"checkpoint file not found: {path!r}")
  if not path.endswith(".safetensors") and is_torchscript_archive(path):
    if not allow_torchscript:
      raise UnsafeCheckpointError(
        f"{path!r} is a TorchScript archive (OpenAI's CLIP .pt files are). Reading it runs "
        f"torch.jit.load, which executes the code stored in the archive. Pass "
        f"{TORCHSCRIPT_FLAG}=True (--{TORCHSCRIPT_FLAG} on the command line) only for a file "
        f"from a source you trust, or convert it once to .safetensors / a plain state-dict .pth."
      )
    import torch

    module = torch.jit.load(path, map_location="cpu")
    return {k: v for k, v in module.state_dict().items()}
  return checkpoint_io.read_checkpoint(path)


def to_safetensors(src: str, dst: str, allow_torchscript: bool = False) -> str:
  """Rewrite a checkpoint's tensors (flattened, ``"a.b"`` keys) as ``dst`` ``.safetensors``, so a
  TorchScript archive needs the flag (and runs its code) once, and never again.

  Args:
    src: any readable checkpoint.
    dst: the ``.safetensors`` file to write.
    allow_torchscript: as in `read_checkpoint`.

  Returns:
    ``dst``.
  """
  from safetensors.numpy import save_file

  obj = read_checkpoint(src, allow_torchscript)
  flat = {}

  def walk(prefix, o):
    if hasattr(o, "shape"):
      flat[prefix] = np.ascontiguousarray(to_numpy(o, float32=True))
    elif isinstance(o, Mapping):
      for k, v in o.items():
        walk(f"{prefix}.{k}" if prefix else str(k), v)

  walk("", obj)
  if not dst.endswith(".safetensors"):
    raise ValueError(f"to_safetensors: destination {dst!r} must end in .safetensors")
  save_file(flat, dst)
  return dst


def load_foreign_state_dict(
  path_or_state_dict: Any, unwrap: Iterable[str], allow_torchscript: bool = False
) -> dict:
  """The flat state dict of a checkpoint.

  Args:
    path_or_state_dict: a file (read by `read_checkpoint`) or an in-memory mapping.
    unwrap: container keys tried in order (``state_dict``, ``model``, ``r3m``...); the first
      present is descended into.
    allow_torchscript: as in `read_checkpoint`.

  Returns:
    Flat ``{key: np.ndarray}``.
  """
  if isinstance(path_or_state_dict, (str, os.PathLike)):
    path_or_state_dict = read_checkpoint(path_or_state_dict, allow_torchscript)
  return checkpoint_io.to_state_dict(path_or_state_dict, tuple(unwrap))


def torch_to_flax_array(leaf_name: str, value: np.ndarray) -> np.ndarray:
  """PyTorch -> Flax layout for one tensor given the Flax leaf name.

  Args:
    leaf_name: the Flax leaf (``kernel`` is transposed: OIHW -> HWIO, [out, in] -> [in, out]).
    value: the torch tensor as numpy.

  Returns:
    The array in Flax layout.
  """
  if leaf_name == "kernel":
    if value.ndim == 4:  # Conv2d OIHW -> HWIO
      return np.transpose(value, (2, 3, 1, 0))
    if value.ndim == 2:  # Linear [out, in] -> [in, out]
      return value.T
  return value


def convert_by_rules(
  state_dict: Mapping[str, Any],
  template: Mapping[str, Any],
  rule: Callable[[tuple[str, ...]], str],
  where: str,
  ignore: Iterable[str] = (r".*num_batches_tracked$",),
) -> dict:
  """Build Flax variables shaped like ``template`` from a flat torch ``state_dict``.

  Kernels are transposed from PyTorch's layout (``Linear`` ``[out, in]`` -> ``[in, out]``;
  ``Conv2d`` ``OIHW`` -> ``HWIO``).

  Args:
    state_dict: flat ``{torch key: array}``.
    template: the variables' shapes (``jax.eval_shape`` of ``model.init``).
    rule: ``path -> torch key`` naming the source of each Flax leaf.
    where: name used in error messages.
    ignore: regexes of unused torch keys that are allowed.

  Returns:
    The variables tree. Any missing key, unused key not matched by ``ignore`` or shape mismatch
    raises `CheckpointMismatchError` listing the missing and unexpected keys.
  """
  flat = traverse_util.flatten_dict(dict(template))
  ignore_re = [re.compile(p) for p in ignore]
  out, missing, shape_errors, used = {}, [], [], set()
  for path, leaf in flat.items():
    key = rule(path)
    if key not in state_dict:
      missing.append(key)
      continue
    used.add(key)
    value = torch_to_flax_array(path[-1], to_numpy(state_dict[key], float32=True))
    if tuple(value.shape) != tuple(leaf.shape):
      shape_errors.append(
        f"{key}: file {tuple(value.shape)} vs model {tuple(leaf.shape)} ({'/'.join(path)})"
      )
      continue
    out[path] = np.ascontiguousarray(value, dtype=np.float32)
  unexpected = [k for k in state_dict if k not in used and not any(r.match(k) for r in ignore_re)]
  if missing or unexpected or shape_errors:
    raise CheckpointMismatchError(where, missing, unexpected, shape_errors)
  return traverse_util.unflatten_dict(out)


def flax_leaf_to_torch(path: tuple[str, ...]) -> str:
  """Default leaf renaming: ``kernel|scale -> weight``, ``bias``, BN ``mean|var -> running_*``;
  module names joined by ``.`` with ``name_{i}`` -> ``name.{i}``.

  Args:
    path: ``(collection, *modules, leaf)`` of a Flax variable.

  Returns:
    The torch state-dict key.
  """
  collection, *mods, leaf = path
  leaf = {"kernel": "weight", "scale": "weight", "mean": "running_mean", "var": "running_var"}.get(
    leaf, leaf
  )
  mods = [re.sub(r"_(\d+)$", r".\1", m) for m in mods]
  return ".".join(mods + [leaf])
