"""The saved-policy file (``*.policy.msgpack``): one msgpack holding a JSON ``meta`` string, the BC
head's variables and the frozen encoder's variables, so `Policy.load` needs only its path.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
from typing import Any

import numpy as np

from vipro_jax import atomic_io

FORMAT = "vipro_jax.policy/1"
SUFFIX = ".policy.msgpack"
# Model classes a policy file may name: only this project's encoders are rebuilt from a file.
_MODEL_PACKAGES = ("vipro_jax.models.",)
_SKIP_FIELDS = ("parent", "name")


def _to_host(tree):
  import jax

  return jax.tree_util.tree_map(lambda x: np.asarray(jax.device_get(x)), tree)


def model_description(model) -> dict:
  """The class and dataclass fields that rebuild a Flax encoder.

  Args:
    model: a Flax module of ``vipro_jax.models``.

  Returns:
    ``{"class": "module:QualName", "fields": {...}}`` (JSON-ready; dtypes as ``{"dtype": name}``).
    ValueError naming the field when one cannot be stored (e.g. a callable).
  """
  import jax.numpy as jnp

  cls = type(model)
  where = f"{cls.__module__}:{cls.__qualname__}"
  if not where.startswith(_MODEL_PACKAGES):
    raise ValueError(f"save_policy: encoder class {where} is not a vipro_jax.models class")
  fields = {}
  for f in dataclasses.fields(model):
    if f.name in _SKIP_FIELDS:
      continue
    v = getattr(model, f.name)
    if v is None or isinstance(v, (bool, int, float, str)):
      fields[f.name] = v
    elif isinstance(v, (tuple, list)) and all(isinstance(x, (bool, int, float, str)) for x in v):
      fields[f.name] = {"tuple": list(v)}
    else:
      try:
        fields[f.name] = {"dtype": jnp.dtype(v).name}
      except TypeError as e:
        raise ValueError(
          f"save_policy: field {f.name}={v!r} of {where} cannot be stored in a policy file"
        ) from e
  return {"class": where, "fields": fields}


def build_model(desc: dict, **overrides):
  """Rebuilds the encoder of `model_description`.

  Args:
    desc: ``{"class", "fields"}``.
    **overrides: fields to replace (e.g. the CPU performance options).

  Returns:
    The Flax module. ValueError for a class outside ``vipro_jax.models``.
  """
  import jax.numpy as jnp

  where = desc["class"]
  if not where.startswith(_MODEL_PACKAGES):
    raise ValueError(f"policy file names encoder class {where!r}, not a vipro_jax.models class")
  mod, _, name = where.partition(":")
  cls = getattr(importlib.import_module(mod), name)
  kw = {}
  for k, v in desc["fields"].items():
    if isinstance(v, dict) and "dtype" in v:
      v = jnp.dtype(v["dtype"]).type
    elif isinstance(v, dict) and "tuple" in v:
      v = tuple(v["tuple"])
    kw[k] = v
  kw.update(overrides)
  return cls(**kw)


def write_policy(path: str, meta: dict, head_variables: dict, encoder_variables: dict) -> str:
  """Writes a policy file atomically.

  Args:
    path: destination (``*.policy.msgpack``).
    meta: JSON-ready description (cameras, sizes, bounds, preprocessing, encoder description).
    head_variables: ``{"params", "batch_stats"}`` of one BC head.
    encoder_variables: the frozen encoder's variables.

  Returns:
    ``path``.
  """
  from flax import serialization

  payload = {
    "format": FORMAT,
    "meta": json.dumps(dict(meta, format=FORMAT), sort_keys=True),
    "head": _to_host(dict(head_variables)),
    "encoder": _to_host(dict(encoder_variables)),
  }
  atomic_io.write_bytes(path, serialization.msgpack_serialize(payload))
  return path


def read_policy(path: str) -> tuple[dict, dict, dict]:
  """Reads a policy file.

  Args:
    path: a file written by `write_policy`.

  Returns:
    ``(meta, head_variables, encoder_variables)``. FileNotFoundError when missing, ValueError when
    it is not a policy file of this format.
  """
  from flax import serialization

  with open(path, "rb") as f:
    data = f.read()
  try:
    payload = serialization.msgpack_restore(data)
  except Exception as e:  # noqa: BLE001  (any decoding failure means "not a policy file")
    raise ValueError(f"{path} is not a policy file ({FORMAT}): {e}") from e
  if not isinstance(payload, dict) or payload.get("format") != FORMAT:
    got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
    raise ValueError(f"{path} is not a policy file of format {FORMAT} (found {got!r})")
  return json.loads(payload["meta"]), payload["head"], payload["encoder"]


def policy_path(result_json_path: str) -> str:
  """Where the policy of a result JSON lives: ``<cell>.json`` -> ``<cell>.policy.msgpack``.

  Args:
    result_json_path: the cell's result path.

  Returns:
    The policy path beside it.
  """
  base = (
    result_json_path[: -len(".json")] if result_json_path.endswith(".json") else result_json_path
  )
  return base + SUFFIX


def encoder_variables_digest(variables: Any) -> str:
  """sha256 of the encoder's parameter bytes (recorded in the meta; checked at load).

  Args:
    variables: the encoder's variables.

  Returns:
    The hex digest.
  """
  import hashlib

  import jax

  h = hashlib.sha256()
  leaves = jax.tree_util.tree_flatten_with_path(variables)[0]
  for kp, leaf in sorted(leaves, key=lambda t: jax.tree_util.keystr(t[0])):
    a = np.ascontiguousarray(np.asarray(leaf))
    h.update(jax.tree_util.keystr(kp).encode())
    h.update(str(a.dtype).encode() + str(a.shape).encode())
    h.update(a.tobytes())
  return h.hexdigest()
