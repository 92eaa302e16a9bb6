"""torchvision ResNet checkpoints <-> Flax variables of `vipro_jax.models.resnet.ResNet`
(`load_resnet`, `export_resnet`; conv ``OIHW`` <-> ``HWIO``, Linear ``[out, in]`` <->
``[in, out]``).
"""

from __future__ import annotations

from typing import Any, Iterable

import jax
import numpy as np
from flax import traverse_util

from vipro_jax.convert.checkpoint_io import load_state_dict, strip_prefixes
from vipro_jax.models.resnet import BOTTLENECK, STAGE_SIZES, ResNet, resnet


def _arch_depth(arch: str) -> int:
  resnet(arch)  # validates the name
  return int(arch[6:])


def _conv_names(depth: int) -> list[tuple[str, str]]:
  """(torch prefix, flax path) for every conv and BN, in torchvision naming."""
  pairs = [("conv1", "conv1"), ("bn1", "bn1")]
  n_conv = 3 if BOTTLENECK[depth] else 2
  for stage, blocks in enumerate(STAGE_SIZES[depth]):
    for b in range(blocks):
      tp, fp = f"layer{stage + 1}.{b}", f"layer{stage + 1}_{b}"
      for i in range(1, n_conv + 1):
        pairs += [(f"{tp}.conv{i}", f"{fp}/conv{i}"), (f"{tp}.bn{i}", f"{fp}/bn{i}")]
      if b == 0 and (stage > 0 or BOTTLENECK[depth]):
        pairs += [
          (f"{tp}.downsample.0", f"{fp}/downsample_conv"),
          (f"{tp}.downsample.1", f"{fp}/downsample_bn"),
        ]
  return pairs


def resnet_state_dict_to_flax(
  state_dict: dict[str, np.ndarray],
  arch: str,
  num_classes: int | None = None,
  source: str = "state dict",
) -> dict[str, Any]:
  """Map a prefix-free torchvision ResNet state dict to ``{"params", "batch_stats"}``.

  Args:
    state_dict: flat torchvision keys.
    arch: ``resnet18`` ... ``resnet101``.
    num_classes: map ``fc.*`` too; None ignores it.
    source: names the checkpoint in errors.

  Returns:
    The Flax variables; ValueError lists missing and unexpected keys.
  """
  depth = _arch_depth(arch)
  params, stats, used = {}, {}, set()
  missing = []

  def take(key):
    if key not in state_dict:
      missing.append(key)
      return None
    used.add(key)
    return np.asarray(state_dict[key], np.float32)

  for tp, fp in _conv_names(depth):
    if "conv" in fp.split("/")[-1]:
      w = take(f"{tp}.weight")
      if w is not None:
        params[f"{fp}/kernel"] = w.transpose(2, 3, 1, 0)
    else:
      for tk, fk, dst in (
        ("weight", "scale", params),
        ("bias", "bias", params),
        ("running_mean", "mean", stats),
        ("running_var", "var", stats),
      ):
        v = take(f"{tp}.{tk}")
        if v is not None:
          dst[f"{fp}/{fk}"] = v
      if f"{tp}.num_batches_tracked" in state_dict:
        used.add(f"{tp}.num_batches_tracked")
  if num_classes is not None:
    w, b = take("fc.weight"), take("fc.bias")
    if w is not None and w.shape[0] != num_classes:
      raise ValueError(f"{source}: fc.weight has {w.shape[0]} classes, num_classes={num_classes}")
    if w is not None:
      params["fc/kernel"], params["fc/bias"] = w.T, b
  else:
    used.update(k for k in state_dict if k.startswith("fc."))
  unexpected = sorted(set(state_dict) - used)
  if missing or unexpected:
    raise ValueError(
      f"{source} does not match torchvision {arch} (num_classes={num_classes}): "
      f"missing keys {missing[:20]}{' ...' if len(missing) > 20 else ''} ({len(missing)} in all); "
      f"unexpected keys {unexpected[:20]}{' ...' if len(unexpected) > 20 else ''} ({len(unexpected)} in all)"
    )
  return {
    "params": traverse_util.unflatten_dict(params, sep="/"),
    "batch_stats": traverse_util.unflatten_dict(stats, sep="/"),
  }


def check_shapes(model: ResNet, variables: dict[str, Any], source: str = "checkpoint") -> None:
  """Fail naming the first tensor whose shape differs from a freshly initialised ``model``.

  Args:
    model: the `ResNet`.
    variables: converted variables.
    source: names the checkpoint in errors.

  Returns:
    None.
  """
  import jax.numpy as jnp

  ref = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3))))
  flat_ref = traverse_util.flatten_dict(ref, sep="/")
  flat = traverse_util.flatten_dict(variables, sep="/")
  for k, v in flat_ref.items():
    if k not in flat:
      raise ValueError(f"{source}: missing {k}")
    if tuple(flat[k].shape) != tuple(v.shape):
      raise ValueError(
        f"{source}: {k} has shape {tuple(flat[k].shape)}, the model needs {tuple(v.shape)}"
      )


def load_resnet(
  path_or_state_dict: Any,
  arch: str = "resnet50",
  num_classes: int | None = None,
  prefixes: Iterable[str] = ("module.", "encoder."),
  **model_kwargs,
):
  """Build ``ResNet`` for ``arch`` and its variables from a torchvision-format checkpoint.

  Every tensor is mapped or the load fails naming the missing and unexpected keys. BN
  weight/bias -> scale/bias (params), running mean/var -> mean/var (batch_stats).

  Args:
    path_or_state_dict: a ``.pth`` file (``torch.load(weights_only=True)``), a ``.safetensors``
      file, or an in-memory state dict.
    arch: ``resnet18`` ... ``resnet101``.
    num_classes: keep the ``fc`` classifier with that many classes; None ignores it (features).
    prefixes: key prefixes stripped first.
    **model_kwargs: further `ResNet` fields.

  Returns:
    ``(model, variables)``.
  """
  source = (
    str(path_or_state_dict)
    if isinstance(path_or_state_dict, (str, bytes)) or hasattr(path_or_state_dict, "__fspath__")
    else "state dict"
  )
  sd = strip_prefixes(load_state_dict(path_or_state_dict), prefixes)
  variables = resnet_state_dict_to_flax(sd, arch, num_classes, source=source)
  model = resnet(arch, num_classes=num_classes, **model_kwargs)
  check_shapes(model, variables, source)
  return model, jax.tree_util.tree_map(np.asarray, variables)


def export_resnet(variables: dict[str, Any], arch: str) -> dict[str, np.ndarray]:
  """Inverse of `load_resnet`.

  Args:
    variables: Flax ``{"params", "batch_stats"}`` of a ResNet.
    arch: its arch.

  Returns:
    A torchvision-loadable state dict of numpy arrays (``num_batches_tracked`` set to 0).
  """
  depth = _arch_depth(arch)
  params = traverse_util.flatten_dict(jax.device_get(variables["params"]), sep="/")
  stats = traverse_util.flatten_dict(jax.device_get(variables.get("batch_stats", {})), sep="/")
  out = {}
  for tp, fp in _conv_names(depth):
    if "conv" in fp.split("/")[-1]:
      out[f"{tp}.weight"] = np.asarray(params[f"{fp}/kernel"]).transpose(3, 2, 0, 1)
    else:
      out[f"{tp}.weight"] = np.asarray(params[f"{fp}/scale"])
      out[f"{tp}.bias"] = np.asarray(params[f"{fp}/bias"])
      out[f"{tp}.running_mean"] = np.asarray(stats[f"{fp}/mean"])
      out[f"{tp}.running_var"] = np.asarray(stats[f"{fp}/var"])
      out[f"{tp}.num_batches_tracked"] = np.zeros((), np.int64)
  if "fc/kernel" in params:
    out["fc.weight"] = np.asarray(params["fc/kernel"]).T
    out["fc.bias"] = np.asarray(params["fc/bias"])
  return {k: np.ascontiguousarray(v) for k, v in out.items()}
