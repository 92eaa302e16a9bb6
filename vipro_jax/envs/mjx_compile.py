"""How MJX programs compile: XLA CPU options scoped to them (`compiler_options`, `jit`), and the
persistent compilation cache every entry point that compiles MJX turns on (`enable_cache`).
"""

from __future__ import annotations

import os
from importlib import metadata
from typing import Any, Callable

import jax

# XLA's CPU backend spends minutes optimising MJX's large graphs (docs/measurements.md, MJX
# scenes): at optimisation level 0 and without the MLIR fusion emitters the same program compiles
# several times faster. Scoped to MJX programs: the ResNets run slower under them.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
MODES = ("fast_compile", "xla_default")
CACHE_ENV = "VIPRO_JAX_COMPILATION_CACHE"


def check_mode(mode: str) -> str:
  """Validates a compile mode.

  Args:
    mode: "fast_compile" (`FAST_COMPILE` on a CPU) or "xla_default" (XLA's own optimisation).

  Returns:
    The mode; ValueError naming the valid ones otherwise.
  """
  if mode not in MODES:
    raise ValueError(f"MJX compile mode {mode!r}; valid: {list(MODES)}")
  return mode


def compiler_options(mode: str = "fast_compile", backend: str | None = None) -> dict | None:
  """Per-compilation XLA options of an MJX program.

  Args:
    mode: see `check_mode`.
    backend: the jax backend compiled for (default: jax's default backend).

  Returns:
    The options for ``jax.jit(..., compiler_options=...)``; None off the CPU or in
    "xla_default" mode.
  """
  check_mode(mode)
  backend = backend or jax.default_backend()
  return dict(FAST_COMPILE) if mode == "fast_compile" and backend == "cpu" else None


def jit(fn: Callable, mode: str = "fast_compile", **kwargs: Any) -> Callable:
  """`jax.jit` of an MJX program with `compiler_options(mode)`.

  Args:
    fn: the function (arrays and pytrees in and out).
    mode: see `check_mode`.
    **kwargs: passed to `jax.jit` (donate_argnums, ...).

  Returns:
    The jitted function.
  """
  return jax.jit(fn, compiler_options=compiler_options(mode), **kwargs)


def xla_flags(mode: str = "fast_compile") -> str:
  """The same options as an ``XLA_FLAGS`` string, for programs that jit outside this code
  (brax's trainer): set before jax first compiles, in a process that compiles MJX only.

  Args:
    mode: see `check_mode`.

  Returns:
    The flags ("" in "xla_default" mode).
  """
  check_mode(mode)
  if mode != "fast_compile":
    return ""
  return " ".join(f"--{k}={str(v).lower()}" for k, v in FAST_COMPILE.items())


def configure_process(mode: str = "fast_compile", cache: str | None = None) -> dict[str, str]:
  """Settings for a process whose programs are MJX programs jitted by other code (brax's PPO):
  `xla_flags` appended to ``XLA_FLAGS`` on a CPU (before jax's backend starts) and `enable_cache`.

  Args:
    mode: see `check_mode`.
    cache: the compilation cache directory (None: `default_cache_dir`; "": off).

  Returns:
    ``{"xla_flags": what was added, "cache_dir": the cache in use}``.
  """
  flags = xla_flags(mode)
  if flags and not accelerator_plugin_installed():
    current = os.environ.get("XLA_FLAGS", "")
    missing = " ".join(f for f in flags.split() if f.split("=")[0] not in current)
    os.environ["XLA_FLAGS"] = f"{current} {missing}".strip()
    flags = missing
  else:
    flags = ""
  return {"xla_flags": flags, "cache_dir": enable_cache(cache)}


def accelerator_plugin_installed() -> bool:
  """Whether a jax GPU/TPU plugin is installed (XLA_FLAGS must be set before jax's backend starts,
  so the backend cannot be asked; level-0 optimisation would slow a GPU's programs too).

  Returns:
    True when a ``jax-cuda*``, ``jax-rocm*`` or ``libtpu`` distribution is installed.
  """
  names = {(d.metadata["Name"] or "").lower().replace("_", "-") for d in metadata.distributions()}
  return any(n.startswith(("jax-cuda", "jax-rocm", "libtpu")) for n in names)


def default_cache_dir() -> str:
  """Returns: ``$VIPRO_JAX_COMPILATION_CACHE``, else ``~/.cache/vipro_jax/jax``."""
  return os.environ.get(CACHE_ENV) or os.path.join(
    os.path.expanduser("~"), ".cache", "vipro_jax", "jax"
  )


def enable_cache(path: str | None = None) -> str:
  """Turns on jax's persistent compilation cache (a second process start reuses compiled MJX).

  Args:
    path: the cache directory (default `default_cache_dir`); "" leaves the cache off.

  Returns:
    The directory in use ("" when off).
  """
  path = default_cache_dir() if path is None else path
  if not path:
    return ""
  os.makedirs(path, exist_ok=True)
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_enable_compilation_cache", True)
  # Cache every MJX program, however small or quick (the defaults skip sub-second compiles).
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  return path
