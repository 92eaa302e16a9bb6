"""Test-wide settings: they must be in place before jax or mujoco is first imported.

- 8 forced CPU devices, so sharded-vs-unsharded tests can build an 8-way mesh; single-device code
  still runs on device 0.
- Headless rendering over EGL unless the caller chose another backend.
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
# Tests run on 2 cores; keep compiled functions across tests inside one process.
os.environ.setdefault("JAX_ENABLE_COMPILATION_CACHE", "false")
