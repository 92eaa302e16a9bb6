"""Test-wide settings: they must be in place before jax or mujoco is first imported.

- 8 forced CPU devices, so sharded-vs-unsharded tests can build an 8-way mesh; single-device code
  still runs on device 0.
- XLA's CPU backend at optimisation level 0 and without its MLIR fusion emitters: compiling, not
  running, is most of a test's time on tiny models; both compile faster (BUILD_NOTES.md, the suite
  budget). Real runs and benchmarks keep XLA's defaults.
- Headless rendering over EGL unless the caller chose another backend.
- Ctrl-C delivered as Python's KeyboardInterrupt even when the suite was started with SIGINT
  ignored (a background job of a non-interactive shell, nohup): the interrupt tests send real
  SIGINTs to this process and to the entry points they start, which inherit an ignored signal.
"""

import os
import signal

TEST_XLA_FLAGS = (
  "--xla_force_host_platform_device_count=8 --xla_backend_optimization_level=0"
  " --xla_cpu_use_fusion_emitters=false"
)
os.environ.setdefault("XLA_FLAGS", TEST_XLA_FLAGS)
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
# Tests run on 2 cores; keep compiled functions across tests inside one process.
os.environ.setdefault("JAX_ENABLE_COMPILATION_CACHE", "false")

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
  signal.signal(signal.SIGINT, signal.default_int_handler)

import pytest  # noqa: E402

# Slow tests (whole MJX episodes on a CPU, up to an hour) get a longer limit than the suite's
# default `timeout` unless they set their own with @pytest.mark.timeout(N).
SLOW_TIMEOUT_S = 4 * 3600


def pytest_collection_modifyitems(config, items):
  del config
  for item in items:
    if item.get_closest_marker("slow") and not item.get_closest_marker("timeout"):
      item.add_marker(pytest.mark.timeout(SLOW_TIMEOUT_S))
