"""How MJX programs compile: XLA CPU options scoped to them (`compiler_options`, `jit`), the
persistent compilation cache every entry point that compiles MJX turns on (`enable_cache`), and
`StoredProgram`, a jitted program whose traced StableHLO is kept on disk beside that cache.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import time
import warnings
from importlib import metadata
from typing import Any, Callable

import jax
import numpy as np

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


EXPORTED_SUBDIR = "exported"


def source_fingerprint(package_dir: str | None = None) -> str:
  """A hash of every ``.py`` file of the package (a stored program is stale once its code
  changes).

  Args:
    package_dir: the package's directory (default: ``vipro_jax``'s).

  Returns:
    A hex digest.
  """
  here = os.path.abspath(__file__)  # vipro_jax/envs/mjx/compile.py
  root = package_dir or os.path.dirname(os.path.dirname(os.path.dirname(here)))
  h = hashlib.sha256()
  for dirpath, dirnames, filenames in os.walk(root):
    dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
    for name in sorted(f for f in filenames if f.endswith(".py")):
      path = os.path.join(dirpath, name)
      h.update(os.path.relpath(path, root).encode())
      with open(path, "rb") as f:
        h.update(f.read())
  return h.hexdigest()


def _versions() -> dict[str, str]:
  out = {}
  for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx"):
    try:
      out[name] = metadata.version(name)
    except metadata.PackageNotFoundError:
      out[name] = ""
  return out


class StoredProgram:
  """``jit(fn)`` whose traced program (`jax.export`'s serialized StableHLO and output structure)
  is kept under ``CACHE/exported``, so a second process skips tracing as well as XLA's compile.

  MJX's step takes ~10 s to trace in Python on a CPU, which jax's persistent cache cannot hold (it
  keys compiled XLA programs by their HLO, which tracing produces). A stored program is keyed by
  `name`, the caller's `fingerprint` (everything `fn` closes over: model, settings, data), the
  package's source (`source_fingerprint`), the jax / mujoco versions, the compile mode and the
  arguments' structure, shapes and dtypes: any change traces afresh. Every call, first or not, runs
  the deserialized program (``Exported.call``), so a cold and a warm process compile the same
  module and the second one reads XLA's result from the cache. With the cache off
  (``cache_dir=""``) it is a plain `jit`.
  """

  def __init__(
    self,
    fn: Callable,
    name: str,
    fingerprint: str,
    mode: str = "fast_compile",
    cache_dir: str | None = None,
  ):
    """Args:
    fn: a function of arrays and pytrees (what it closes over is in `fingerprint`).
    name: names the program in errors and file names.
    fingerprint: a string that changes whenever what `fn` closes over changes.
    mode: see `check_mode`.
    cache_dir: the compilation cache directory (None: jax's configured one, if any; "": off).
    """
    self.fn = fn
    self.name = name
    self.fingerprint = fingerprint
    self.mode = check_mode(mode)
    if cache_dir is None:
      cache_dir = jax.config.jax_compilation_cache_dir or ""
    self.dir = os.path.join(cache_dir, EXPORTED_SUBDIR) if cache_dir else ""
    self._programs: dict[tuple, Callable] = {}

  def key(self, in_tree: Any, sig: tuple) -> str:
    """The storage key of one argument signature.

    Args:
      in_tree: the arguments' treedef.
      sig: their leaves' ``(shape, dtype)``.

    Returns:
      A hex digest.
    """
    blob = json.dumps(
      {
        "name": self.name,
        "fingerprint": self.fingerprint,
        "source": _source_fingerprint(),
        "versions": _versions(),
        "mode": self.mode,
        "backend": jax.default_backend(),
        "tree": _tree_digest(in_tree),
        "sig": [[list(shape), dtype] for shape, dtype in sig],
      },
      sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:32]

  def lower(self, *args) -> "StoredLowered":
    """Reads the stored program of these arguments' signature, or traces and stores it.

    Args:
      *args: example arguments (arrays and pytrees; only shapes and dtypes are used).

    Returns:
      A `StoredLowered` (``compile()`` it); ``stats`` says whether it was read and how long
      tracing or reading took.
    """
    leaves, in_tree = jax.tree.flatten(args)
    specs = [jax.ShapeDtypeStruct(np.shape(x), _dtype(x)) for x in leaves]
    sig = tuple((tuple(s.shape), str(s.dtype)) for s in specs)
    path = os.path.join(self.dir, f"{self.name}-{self.key(in_tree, sig)}") if self.dir else ""
    t0 = time.perf_counter()
    read = _read_stored(path, self.name) if path else None
    if read is not None:
      exported, out_tree = read
      return StoredLowered(
        self,
        specs,
        exported,
        out_tree,
        {"stored": True, "read_s": time.perf_counter() - t0, "trace_s": 0.0, "path": path},
      )
    box = []

    def flat(*xs):
      out_leaves, tree = jax.tree.flatten(self.fn(*jax.tree.unflatten(in_tree, list(xs))))
      box.append(tree)
      return out_leaves

    exported = jax.export.export(jax.jit(flat))(*specs)
    if path:
      _write_stored(path, exported, box[0])
    stats = {"stored": False, "read_s": 0.0, "trace_s": time.perf_counter() - t0, "path": path}
    return StoredLowered(self, specs, exported, box[0], stats)

  def __call__(self, *args):
    """Runs the program (built on the first call of each argument signature).

    Args:
      *args: the arguments of `fn`.

    Returns:
      ``fn(*args)``.
    """
    leaves, in_tree = jax.tree.flatten(args)
    sig = (in_tree, tuple((tuple(np.shape(x)), str(_dtype(x))) for x in leaves))
    if sig not in self._programs:
      self._programs[sig] = self.lower(*args).compile()
    return self._programs[sig](*args)


class StoredLowered:
  """A `StoredProgram` read or traced for one argument signature; ``compile()`` runs XLA (a
  persistent-cache hit when a process compiled it before)."""

  def __init__(
    self, program: StoredProgram, specs: list, exported: Any, out_tree: Any, stats: dict
  ):
    self.program, self.specs, self.exported, self.out_tree = program, specs, exported, out_tree
    self.stats = stats

  def compile(self) -> Callable:
    """Returns: the compiled program, a function of the original (pytree) arguments; its
    ``stats`` add ``xla_s``, the compile's seconds."""
    t0 = time.perf_counter()
    compiled = jit(self.exported.call, mode=self.program.mode).lower(*self.specs).compile()
    out_tree = self.out_tree

    def run(*args):
      return jax.tree.unflatten(out_tree, compiled(*jax.tree.leaves(args)))

    run.stats = dict(self.stats, xla_s=time.perf_counter() - t0)
    return run


def _read_stored(path: str, name: str):
  """``(Exported, out treedef)`` stored at `path`, or None (absent; unreadable: warned)."""
  if not (os.path.exists(path + ".hlo") and os.path.exists(path + ".tree")):
    return None
  try:
    with open(path + ".hlo", "rb") as f:
      exported = jax.export.deserialize(bytearray(f.read()))
    with open(path + ".tree", "rb") as f:
      return exported, pickle.load(f)
  except Exception as e:  # a torn or foreign file: trace again, and say so
    warnings.warn(
      f"{name}: stored program {path}.hlo is unreadable ({e}); tracing again", stacklevel=4
    )
    return None


def _write_stored(path: str, exported: Any, out_tree: Any) -> None:
  """Writes a program's two files atomically (a reader sees the old file or the new one)."""
  os.makedirs(os.path.dirname(path), exist_ok=True)
  for suffix, data in ((".hlo", bytes(exported.serialize())), (".tree", pickle.dumps(out_tree))):
    tmp = f"{path}{suffix}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
      f.write(data)
    os.replace(tmp, path + suffix)


_SOURCE = {}


def _tree_digest(tree: Any) -> str:
  """A digest of a treedef that is the same in every process (its repr prints the addresses of
  the static arrays MJX's dataclasses carry, and its pickle's bytes change once unpickled)."""
  h = hashlib.sha256()

  def canon(aux) -> str:
    if isinstance(aux, (tuple, list)):
      return "(" + ",".join(canon(a) for a in aux) + ")"
    if isinstance(aux, dict):
      return "{" + ",".join(f"{k!r}:{canon(v)}" for k, v in sorted(aux.items(), key=repr)) + "}"
    if isinstance(aux, np.ndarray):
      return f"array{aux.shape}{aux.dtype}:" + hashlib.sha256(np.ascontiguousarray(aux)).hexdigest()
    if hasattr(aux, "_hash_key"):  # mjx's content-hashed array wrapper
      return f"{type(aux).__name__}:{aux._hash_key}"  # pylint: disable=protected-access
    return re.sub(r" at 0x[0-9a-f]+", "", repr(aux))

  def walk(t):
    node = t.node_data()
    if node is not None:
      typ, aux = node
      h.update(f"{typ.__module__}.{typ.__qualname__}|{canon(aux)}|{len(t.children())}".encode())
    else:
      h.update(f"leaf|{t.num_leaves}".encode())
    for child in t.children():
      walk(child)

  walk(tree)
  return h.hexdigest()


def _dtype(x) -> np.dtype:
  return x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype


def _source_fingerprint() -> str:
  if "h" not in _SOURCE:
    _SOURCE["h"] = source_fingerprint()
  return _SOURCE["h"]
