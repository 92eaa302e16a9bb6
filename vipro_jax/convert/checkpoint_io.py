"""Reading foreign checkpoint files safely into ``{name: np.ndarray}`` state dicts (safetensors, or
``torch.load(weights_only=True)``: a file never runs code on load), unwrapping and prefix stripping.
"""

from __future__ import annotations

import os
import re
from typing import Any, Iterable, Mapping

import numpy as np

TORCH_SUFFIXES = (".pth", ".pt", ".tar", ".bin", ".ckpt", ".pkl")
DEFAULT_UNWRAP = ("state_dict", "model", "model_state_dict")


def to_numpy(value: Any, float32: bool = False) -> np.ndarray:
  """A tensor (torch, numpy or array-like) as a numpy array, on the host.

  torch bfloat16 (which numpy lacks) becomes float32; ``float32=True`` casts every floating torch
  tensor to float32 (the importers' rule: Flax parameters are float32).

  Args:
    value: a torch tensor, numpy array or array-like.
    float32: cast floating torch tensors to float32.

  Returns:
    The numpy array.
  """
  if isinstance(value, np.ndarray):
    return value
  if hasattr(value, "detach"):  # torch.Tensor
    t = value.detach().cpu()
    if t.is_floating_point() and (float32 or str(t.dtype) == "torch.bfloat16"):
      t = t.float()
    return t.numpy()
  return np.asarray(value)


def read_checkpoint(path: str | os.PathLike) -> Any:
  """Load the raw object stored in ``path`` (a nested dict of tensors, typically).

  ``.safetensors`` files are read with ``safetensors.numpy`` (no torch needed); ``.pth``, ``.pt``,
  ``.pth.tar``, ``.tar``, ``.bin``, ``.ckpt`` with ``torch.load(..., weights_only=True)``, never
  plain pickle.

  Args:
    path: the checkpoint file.

  Returns:
    The stored object.
  """
  path = os.fspath(path)
  if not os.path.exists(path):
    raise FileNotFoundError(f"checkpoint file not found: {path}")
  if path.endswith(".safetensors"):
    from safetensors.numpy import load_file

    return load_file(path)
  if not path.endswith(TORCH_SUFFIXES):
    raise ValueError(
      f"{path}: unknown checkpoint format; expected .safetensors or a PyTorch file "
      f"({', '.join(TORCH_SUFFIXES)})"
    )
  try:
    import torch
  except ImportError as e:  # pragma: no cover - depends on the install
    raise ImportError(
      f"reading {path} needs PyTorch: pip install 'vipro-jax[torch]' (torch==2.13.0)"
    ) from e
  try:
    return torch.load(path, map_location="cpu", weights_only=True)
  except Exception as e:  # torch raises UnpicklingError / RuntimeError with its own text
    raise ValueError(
      f"{path}: refused by torch.load(weights_only=True) ({type(e).__name__}: {_load_reason(e)}). "
      "Loading it with weights_only=False would run whatever code the file names: never do that "
      "for a file you do not trust. A TorchScript archive or a checkpoint of pickled objects can "
      "be converted to a plain state dict or safetensors where it was made."
    ) from e


def _load_reason(e: Exception) -> str:
  # torch's own text advises re-running with weights_only=False ("will likely succeed") or
  # allow-listing the class: for a file of unknown origin that is the one thing not to do, so
  # only its diagnosis (which global, which opcode) is passed on.
  text = re.sub(r"\x1b\[[0-9;]*m", "", str(e)).replace("WeightsUnpickler error:", "")
  advice = re.compile(
    r"weights_only|Weights only|trust|documentation|Alternatively|safe_globals|two options", re.I
  )
  sentences = [x.strip() for x in re.split(r"(?<=\.)\s+|\n+", text) if x.strip()]
  return " ".join(x for x in sentences if not advice.search(x))[:300]


def to_state_dict(obj: Any, unwrap: Iterable[str] = DEFAULT_UNWRAP) -> dict[str, np.ndarray]:
  """Turn a loaded checkpoint (or an in-memory state dict) into ``{key: np.ndarray}``.

  Args:
    obj: the loaded object.
    unwrap: container keys (``state_dict``, ``model``, ``r3m``...); the first found is descended
      into.

  Returns:
    Flat ``{key: np.ndarray}``.
  """
  if not isinstance(obj, Mapping):
    raise ValueError(
      f"expected a state dict (a mapping of names to tensors), got {type(obj).__name__}"
    )
  for key in unwrap:
    inner = obj.get(key)
    if isinstance(inner, Mapping) and inner and any(hasattr(v, "shape") for v in inner.values()):
      obj = inner
      break
  out = {}
  for k, v in obj.items():
    if hasattr(v, "shape"):
      out[str(k)] = to_numpy(v)
  if not out:
    raise ValueError(
      f"no tensors found in the checkpoint (top-level keys: {sorted(map(str, obj))[:20]})"
    )
  return out


def strip_prefixes(
  state_dict: Mapping[str, np.ndarray], prefixes: Iterable[str] = ("module.", "encoder.")
) -> dict[str, np.ndarray]:
  """Remove any of ``prefixes`` from the front of every key, repeatedly.

  Args:
    state_dict: flat state dict.
    prefixes: wrapper prefixes, e.g. ``module.``, ``encoder.``.

  Returns:
    The renamed dict (``module.encoder.x`` -> ``x``).
  """
  prefixes = tuple(prefixes)
  out = {}
  for k, v in state_dict.items():
    changed = True
    while changed:
      changed = False
      for p in prefixes:
        if k.startswith(p):
          k, changed = k[len(p) :], True
    out[k] = v
  return out


def select_prefix(state_dict: Mapping[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
  """Keep only keys under ``prefix`` (dropping it); error if there are none.

  Args:
    state_dict: flat state dict.
    prefix: e.g. ``backbone.0.body.``.

  Returns:
    The selected, renamed dict.
  """
  out = {k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix)}
  if not out:
    sample = sorted(state_dict)[:10]
    raise ValueError(f"no keys start with {prefix!r}; first keys in the file: {sample}")
  return out


def load_state_dict(
  path_or_state_dict: Any, unwrap: Iterable[str] = DEFAULT_UNWRAP
) -> dict[str, np.ndarray]:
  """A path (read safely) or an in-memory mapping -> ``{key: np.ndarray}``.

  Args:
    path_or_state_dict: a checkpoint file or a mapping.
    unwrap: as in `to_state_dict`.

  Returns:
    Flat ``{key: np.ndarray}``.
  """
  if isinstance(path_or_state_dict, (str, os.PathLike)):
    return to_state_dict(read_checkpoint(path_or_state_dict), unwrap)
  return to_state_dict(path_or_state_dict, unwrap)
