"""MJX compile settings: options scoped per program, XLA_FLAGS for brax's trainer, the persistent
compilation cache reused by a second process (jax's own cache-hit events, not timings) and the
stored traced programs beside it."""

import json
import os
import subprocess
import sys

import jax
import pytest

from vipro_jax.envs.mjx import compile as mjx_compile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# One MJX program (the batched start of drawer-open's scene) compiled through mjx_compile.jit with
# the cache on; prints jax's cache hit / miss events.
CHILD = r"""
import json, sys
import jax
from jax import monitoring
events = []
monitoring.register_event_listener(lambda name, **kw: events.append(name))
from vipro_jax.envs.mjx import compile as mjx_compile
from vipro_jax.envs.mjx import env as mjx_env
mjx_compile.enable_cache(sys.argv[1])
env = mjx_env.make_brax_env("metaworld", "drawer-open", seeds=[0, 1])
keys = jax.random.split(jax.random.PRNGKey(0), 2)
fn = mjx_compile.jit(jax.vmap(env.start))
jax.block_until_ready(fn(env.bank, keys))
counts = lambda: {
  "hits": sum("cache_hits" in e for e in events),
  "misses": sum("cache_misses" in e for e in events),
}
plain = counts()
# The same MJX program as a StoredProgram: a second process reads its trace and XLA's result.
traced = []
def start(bank, keys):
  traced.append(1)
  return jax.vmap(env.start)(bank, keys)
prog = mjx_compile.StoredProgram(start, "start", env.fingerprint())
run = prog.lower(env.bank, keys).compile()
out = run(env.bank, keys)
ref = fn(env.bank, keys)
import numpy as np
same = all(
  np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
  for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(ref))
)
after = counts()
# A program of the envs' states (MJX's Data in its treedef, whose repr prints addresses).
obs = mjx_compile.StoredProgram(lambda st: st.obs["state"] * 2.0, "obs", env.fingerprint())
read_states = obs.lower(out).stats["stored"]
print(json.dumps(dict(plain, stored=run.stats["stored"], traced=len(traced), same=same,
  stored_hits=after["hits"] - plain["hits"], stored_misses=after["misses"] - plain["misses"],
  read_states=read_states)))
"""


def test_options_are_scoped_to_mjx_programs(monkeypatch):
  assert mjx_compile.compiler_options("fast_compile", "cpu") == mjx_compile.FAST_COMPILE
  assert mjx_compile.compiler_options("fast_compile", "gpu") is None
  assert mjx_compile.compiler_options("xla_default", "cpu") is None
  with pytest.raises(ValueError, match="valid"):
    mjx_compile.compiler_options("fastest")
  flags = mjx_compile.xla_flags("fast_compile")
  assert "--xla_backend_optimization_level=0" in flags
  assert "--xla_cpu_use_fusion_emitters=false" in flags
  assert mjx_compile.xla_flags("xla_default") == ""
  f = lambda x: x * 2.0 + 1.0
  assert float(mjx_compile.jit(f)(1.0)) == 3.0
  # The options reach XLA's compiler (it rejects a name it does not know), a plain jit's do not.
  monkeypatch.setattr(mjx_compile, "FAST_COMPILE", {"xla_no_such_option_zz": 1})
  with pytest.raises(Exception, match="xla_no_such_option_zz"):
    mjx_compile.jit(lambda x: x - 1.0).lower(1.0).compile()
  assert float(jax.jit(lambda x: x - 1.0)(1.0)) == 0.0


def test_configure_process_appends_flags_once(monkeypatch, tmp_path):
  monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
  monkeypatch.setattr(mjx_compile, "enable_cache", lambda path: str(path))
  got = mjx_compile.configure_process("fast_compile", str(tmp_path))
  flags = os.environ["XLA_FLAGS"]
  assert flags.startswith("--xla_force_host_platform_device_count=2 ")
  assert "--xla_backend_optimization_level=0" in flags and got["cache_dir"] == str(tmp_path)
  mjx_compile.configure_process("fast_compile", str(tmp_path))
  assert os.environ["XLA_FLAGS"] == flags  # idempotent
  monkeypatch.setattr(mjx_compile, "accelerator_plugin_installed", lambda: True)
  monkeypatch.setenv("XLA_FLAGS", "")
  assert mjx_compile.configure_process("fast_compile", "")["xla_flags"] == ""
  assert os.environ["XLA_FLAGS"] == ""


def test_a_second_process_reads_the_compiled_mjx_program(tmp_path):
  env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_COMPILATION_CACHE"}
  env.update(PYTHONPATH=ROOT, XLA_FLAGS="")
  cache = str(tmp_path / "cache")
  runs = []
  for _ in range(2):
    out = subprocess.run(
      [sys.executable, "-c", CHILD, cache], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-3000:]
    runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
  first, second = runs
  assert first["misses"] >= 1 and first["hits"] == 0, runs
  assert second["hits"] >= 1 and second["misses"] == 0, runs
  assert os.listdir(cache)
  # The stored program: traced and compiled by the first process, neither by the second.
  assert first["traced"] == 1 and not first["stored"] and first["stored_misses"] >= 1, runs
  assert second["traced"] == 0 and second["stored"], runs
  assert not first["read_states"] and second["read_states"], runs
  assert second["stored_hits"] >= 1 and second["stored_misses"] == 0, runs
  assert first["same"] and second["same"], runs
  assert os.listdir(os.path.join(cache, mjx_compile.EXPORTED_SUBDIR))


def _counting(calls):
  def f(x, y):
    calls.append(1)
    return {"a": x["p"] * 2.0 + y, "b": (y.sum(), x["q"])}

  return f


ARGS = ({"p": jax.numpy.ones(3), "q": jax.numpy.int32(4)}, jax.numpy.arange(3.0))


def test_a_stored_program_is_read_not_traced_and_keyed_by_what_it_closes_over(tmp_path):
  calls = []
  f = _counting(calls)
  first = mjx_compile.StoredProgram(f, "toy", "v1", cache_dir=str(tmp_path))
  out = first(*ARGS)
  assert len(calls) == 1 and float(out["b"][0]) == 3.0 and int(out["b"][1]) == 4
  first(*ARGS)
  assert len(calls) == 1  # compiled once per signature in a process
  again = mjx_compile.StoredProgram(f, "toy", "v1", cache_dir=str(tmp_path))
  run = again.lower(*ARGS).compile()
  assert run.stats["stored"] and len(calls) == 1
  assert jax.numpy.array_equal(run(*ARGS)["a"], out["a"])
  # Another fingerprint (what fn closes over changed), another shape: traced afresh.
  assert (
    not mjx_compile.StoredProgram(f, "toy", "v2", cache_dir=str(tmp_path))
    .lower(*ARGS)
    .stats["stored"]
  )
  longer = ({"p": jax.numpy.ones(4), "q": jax.numpy.int32(4)}, jax.numpy.arange(4.0))
  assert not again.lower(*longer).stats["stored"]
  assert len(calls) == 3
  # The cache off: a plain jit, nothing written.
  off = mjx_compile.StoredProgram(f, "toy", "v1", cache_dir="")
  assert not off.lower(*ARGS).stats["stored"] and off.dir == ""


def test_an_unreadable_stored_program_is_traced_again_with_a_warning(tmp_path):
  calls = []
  f = _counting(calls)
  prog = mjx_compile.StoredProgram(f, "toy", "v1", cache_dir=str(tmp_path))
  path = prog.lower(*ARGS).stats["path"]
  with open(path + ".hlo", "wb") as fh:
    fh.write(b"torn")
  with pytest.warns(UserWarning, match="unreadable"):
    run = mjx_compile.StoredProgram(f, "toy", "v1", cache_dir=str(tmp_path)).lower(*ARGS).compile()
  assert not run.stats["stored"] and len(calls) == 2
  assert float(run(*ARGS)["b"][0]) == 3.0
  # ... and stored again, whole.
  assert (
    mjx_compile.StoredProgram(f, "toy", "v1", cache_dir=str(tmp_path)).lower(*ARGS).stats["stored"]
  )
