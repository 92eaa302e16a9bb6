"""`make(...)`, the one entry point to the batched task API: a `vipro_jax.envs.base.BatchedEnv` of
(suite, task) on the native or MJX backend; the suite table and its checks re-exported from
`suites`.
"""

from __future__ import annotations

from typing import Sequence

from vipro_jax.envs.suites import (  # noqa: F401 (re-exported)
  SUITES,
  SuiteInfo,
  check_cameras,
  check_task,
  default_config,
  list_cameras,
  list_suites,
  list_tasks,
  make_core,
  suite_info,
)

BACKENDS = ("native", "mjx")


def make(
  suite: str,
  task: str,
  cameras: Sequence[str] | None = None,
  image_size: int = 256,
  num_envs: int = 1,
  backend: str = "native",
  seed: int = 0,
  render: bool = True,
  num_threads: int = 0,
  workers: str = "threads",
  core_kwargs: dict | None = None,
  **backend_kwargs,
):
  """Returns a `BatchedEnv` of `num_envs` copies of (suite, task) (see vipro_jax.envs.base).

  ``backend="mjx"`` runs the suite's pure-JAX task core on its MJX scene
  (`mjx_backend.MjxBatchedEnv`; ``**backend_kwargs`` are `mjx_env.default_config` fields there);
  a suite without one is a ValueError. Unknown names raise ValueError listing the valid ones.

  Args:
    suite: a suite name (`list_suites`), e.g. "metaworld" or "kitchen".
    task: one of the suite's tasks.
    cameras: camera names (default: all of the suite's cameras); ignored pixels when render=False.
    image_size: square render size in pixels (uint8 RGB), at least 8.
    num_envs: N >= 1.
    backend: "native" (MuJoCo C, threads over both cores) or "mjx" (jax.vmap of mjx.step).
    seed: base seed; `reset()` without seeds uses seed + episode counter * num_envs + i.
    render: put ``obs["pixels"]`` in every observation.
    num_threads: native worker threads / processes (0 = one per CPU core, capped at num_envs).
    workers: native parallelism, "threads" (one process; only mj_step leaves the GIL) or
      "processes" (one subprocess per core: task logic and rendering run in parallel too).
    core_kwargs: keyword arguments of the suite's task-core factory (the pure-JAX core accepts
      none but ``for_mjx=True``).
    **backend_kwargs: passed to the backend's class.

  Returns:
    The `BatchedEnv`; ValueError on an unknown suite, task, camera, backend or workers value.
  """
  info = suite_info(suite)
  check_task(suite, task)
  cams = check_cameras(suite, list_cameras(suite) if cameras is None else cameras)
  if backend not in BACKENDS:
    raise ValueError(f"unknown backend {backend!r}; valid backends: {list(BACKENDS)}")
  if int(num_envs) < 1:
    raise ValueError(f"num_envs must be >= 1, got {num_envs}")
  if int(image_size) < 8:
    raise ValueError(f"image_size must be >= 8, got {image_size}")
  factory = info.load_factory()
  kw = dict(core_kwargs or {})
  if workers not in ("threads", "processes"):
    raise ValueError(f"unknown workers {workers!r}; valid: ['threads', 'processes']")
  if backend == "native" and workers == "processes" and int(num_envs) > 1:
    from vipro_jax.envs import native

    return native.ProcessBatchedEnv(
      suite,
      task,
      num_envs=int(num_envs),
      num_workers=num_threads,
      cameras=cams,
      image_size=int(image_size),
      render=render,
      seed=seed,
      core_kwargs=core_kwargs,
      **backend_kwargs,
    )
  if backend == "native":
    from vipro_jax.envs import native

    return native.NativeBatchedEnv(
      lambda: factory(task, **kw),
      num_envs=int(num_envs),
      cameras=cams,
      image_size=int(image_size),
      render=render,
      seed=seed,
      num_threads=num_threads,
      **backend_kwargs,
    )
  from vipro_jax.envs import jax_task  # pylint: disable=import-outside-toplevel

  if not jax_task.jax_task_available(suite):
    raise ValueError(
      f"make({suite!r}, backend='mjx'): the suite has no pure-JAX task core, so it cannot run on "
      "MJX; use backend='native'"
    )
  if kw.get("for_mjx", True) is True:
    kw.pop("for_mjx", None)  # implied: the JAX core always runs the task's MJX scene
  if kw:
    raise ValueError(
      f"make({suite!r}, backend='mjx'): core_kwargs {sorted(kw)} do not apply to the pure-JAX "
      "task core (it always runs the task's MJX scene)"
    )
  from vipro_jax.envs.mjx import backend as mjx_backend  # pylint: disable=import-outside-toplevel

  return mjx_backend.MjxBatchedEnv(
    suite,
    task,
    num_envs=int(num_envs),
    cameras=cams,
    image_size=int(image_size),
    render=render,
    seed=seed,
    **backend_kwargs,
  )
