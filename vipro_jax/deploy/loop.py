"""A fixed-rate control loop (`control_loop`) that a robot driver wraps around its camera and command
calls, with per-step latency and missed-deadline accounting, and replay sources of recorded
observations (the project's demos, RLDS episodes) for ``experiments.run_policy``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from vipro_jax import atomic_io


@dataclasses.dataclass
class LoopReport:
  """What one run of `control_loop` did.

  ``latency_s[i]``: time from step i's start (its tick, or later when the previous step overran)
  to its command being sent; ``missed[i]``: the command came after step i's deadline (its tick +
  one period); ``skipped_ticks``: ticks never started because a step overran them.
  """

  hz: float
  actions: np.ndarray  # f32[N, A]
  latency_s: np.ndarray  # f64[N]
  missed: np.ndarray  # bool[N]
  skipped_ticks: int
  wall_s: float

  @property
  def num_steps(self) -> int:
    """Returns: the number of control steps run."""
    return int(len(self.latency_s))

  @property
  def num_missed(self) -> int:
    """Returns: how many steps missed their deadline."""
    return int(np.sum(self.missed))

  def percentiles_ms(self, qs: Sequence[float] = (50, 95, 99)) -> dict[str, float]:
    """Latency percentiles in ms.

    Args:
      qs: the percentiles.

    Returns:
      ``{"p50": ms, ...}`` (NaN when no step ran).
    """
    if not len(self.latency_s):
      return {f"p{q:g}": float("nan") for q in qs}
    return {f"p{q:g}": float(np.percentile(self.latency_s, q) * 1e3) for q in qs}

  def summary(self) -> dict:
    """JSON-ready numbers (no per-step arrays).

    Returns:
      Steps, rate, percentiles, max, missed deadlines and skipped ticks.
    """
    return {
      "steps": self.num_steps,
      "hz": self.hz,
      "period_ms": 1e3 / self.hz,
      **{f"latency_{k}_ms": v for k, v in self.percentiles_ms().items()},
      "latency_max_ms": float(np.max(self.latency_s) * 1e3) if self.num_steps else float("nan"),
      "missed_deadlines": self.num_missed,
      "skipped_ticks": int(self.skipped_ticks),
      "wall_s": float(self.wall_s),
    }


def control_loop(
  act: Callable[[Any], Any],
  observations: Iterable[Any],
  hz: float,
  *,
  command: Callable[[Any, Any], None] | None = None,
  clock: Callable[[], float] = time.perf_counter,
  sleep: Callable[[float], None] = time.sleep,
  max_steps: int | None = None,
) -> LoopReport:
  """Runs ``act`` on each observation at a fixed rate.

  Ticks lie on the grid ``t0 + k / hz``. Each step takes the next observation (on a robot: grabs
  the cameras and reads the joints), computes the action and sends it (``command``), then sleeps
  to the next tick. A step that ends after its deadline (its tick + one period) counts as missed,
  and the loop resumes at the next grid tick after it, so it never runs faster than ``hz`` to
  catch up (the skipped ticks are counted).

  Args:
    act: ``act(observation) -> action``.
    observations: any iterable (a generator reading the robot's sensors, or recorded steps).
    hz: control rate (> 0).
    command: ``command(action, observation)`` sends the action (the robot's command call).
    clock: monotonic seconds (injected in tests).
    sleep: sleeps some seconds (injected in tests).
    max_steps: stop after this many steps.

  Returns:
    A `LoopReport`.
  """
  if not hz or hz <= 0 or not math.isfinite(hz):
    raise ValueError(f"control_loop: hz must be a positive rate, got {hz!r}")
  period = 1.0 / float(hz)
  actions, latency, missed = [], [], []
  skipped = 0
  it = iter(observations)
  t0 = clock()
  k = 0  # index of the current tick on the grid
  while max_steps is None or len(latency) < max_steps:
    start = clock()
    try:
      obs = next(it)
    except StopIteration:
      break
    a = act(obs)
    if command is not None:
      command(a, obs)
    end = clock()
    actions.append(np.asarray(a, np.float32))
    latency.append(end - start)
    deadline = t0 + (k + 1) * period
    late = end > deadline
    missed.append(late)
    nxt = k + 1
    if late:  # resume on the first grid tick after the overrun
      nxt = max(k + 1, int(math.floor((end - t0) / period)) + 1)
      skipped += nxt - (k + 1)
    k = nxt
    wait = t0 + k * period - clock()
    if wait > 0:
      sleep(wait)
  return LoopReport(
    hz=float(hz),
    actions=np.stack(actions) if actions else np.zeros((0, 0), np.float32),
    latency_s=np.asarray(latency, np.float64),
    missed=np.asarray(missed, bool),
    skipped_ticks=skipped,
    wall_s=clock() - t0,
  )


# ------------------------------------------------------------------------------ replay sources
def demo_episodes(directory: str) -> Iterator[dict]:
  """The episodes of a demos directory (one task's, or every task's under a demos root).

  Args:
    directory: a task directory (``manifest.json`` + ``episode_*.npz``) or a root holding them.

  Yields:
    ``{"images": {camera: uint8[T, H, W, 3]}, "proprio": f32[T, P], "actions": f32[T, A],
    "name": "<task dir>/<file>"}``, episodes of any length.
  """
  from vipro_jax.data import demos as demo_io

  if not os.path.isdir(directory):
    raise ValueError(f"demos source {directory!r} is not a directory")
  tdirs = sorted(root for root, _, files in os.walk(directory) if demo_io.MANIFEST in files)
  if not tdirs:
    raise ValueError(f"no demos under {directory!r} (no {demo_io.MANIFEST} found)")
  for tdir in tdirs:
    man = demo_io.read_manifest(tdir)
    for e in man.get("episodes", []):
      path = os.path.join(tdir, e["file"])
      if not os.path.exists(path):
        raise FileNotFoundError(f"{tdir}/{demo_io.MANIFEST} lists {path}, which is missing")
      with np.load(path) as z:
        yield {
          "images": {n[len("pixels_") :]: z[n] for n in z.files if n.startswith("pixels_")},
          "proprio": z["proprio"].astype(np.float32),
          "actions": z["actions"].astype(np.float32) if "actions" in z.files else None,
          "name": os.path.relpath(path, directory),
        }


def steps_of(
  episodes: Iterable[Mapping],
  cameras: Sequence[str],
  camera_map: Mapping[str, str] | None = None,
) -> Iterator[dict]:
  """Flattens episodes into per-step observations for the policy's cameras.

  Args:
    episodes: dicts with ``images`` ``{key: uint8[T, H, W, 3]}`` and ``proprio`` f32[T, P]
      (optionally ``actions``, ``name``).
    cameras: the policy's cameras.
    camera_map: ``{policy camera: source image key}`` where the names differ.

  Yields:
    ``{"images": {camera: uint8[H, W, 3]}, "proprio": f32[P], "episode": i, "step": t,
    "recorded_action": f32[A] | None}``. ValueError naming the available keys when a camera is
    missing.
  """
  camera_map = dict(camera_map or {})
  for i, ep in enumerate(episodes):
    keys = {c: camera_map.get(c, c) for c in cameras}
    # RLDS readers name a camera by the last part of its feature path.
    keys = {
      c: k if k in ep["images"] or "/" not in k else k.rsplit("/", 1)[1] for c, k in keys.items()
    }
    missing = [f"{c} (as {k!r})" if k != c else c for c, k in keys.items() if k not in ep["images"]]
    if missing:
      raise ValueError(
        f"episode {ep.get('name', i)}: no images for camera(s) {missing}; the source has "
        f"{sorted(ep['images'])} (map them with --camera_map=POLICY_CAMERA=SOURCE_KEY)"
      )
    n = len(ep["proprio"])
    rec = ep.get("actions")
    for t in range(n):
      yield {
        "images": {c: ep["images"][k][t] for c, k in keys.items()},
        "proprio": ep["proprio"][t],
        "episode": i,
        "step": t,
        "recorded_action": None if rec is None else rec[t],
      }


def parse_source(text: str) -> tuple[str, str]:
  """``"demos:DIR"`` / ``"rlds:DIR"`` -> ``(kind, DIR)``.

  Args:
    text: the ``--source`` value.

  Returns:
    ``(kind, path)``; ValueError for another form.
  """
  kind, sep, path = str(text).partition(":")
  if not sep or kind not in ("demos", "rlds") or not path:
    raise ValueError(f"--source must be demos:DIR or rlds:DIR, got {text!r}")
  return kind, path


def parse_camera_map(text: str) -> dict[str, str]:
  """``"cam=key,cam2=key2"`` -> ``{"cam": "key", ...}``.

  Args:
    text: the ``--camera_map`` value ("" for none).

  Returns:
    The mapping; ValueError for an item that is not CAMERA=KEY.
  """
  out = {}
  for item in filter(None, (x.strip() for x in str(text or "").split(","))):
    cam, sep, key = item.partition("=")
    if not sep or not cam or not key:
      raise ValueError(f"--camera_map: {item!r} is not POLICY_CAMERA=SOURCE_KEY")
    out[cam] = key
  return out


def source_episodes(
  source: str,
  cameras: Sequence[str],
  camera_map: Mapping[str, str] | None = None,
  *,
  rlds_iter_episodes: Callable | None = None,
  split: str = "train",
  proprio_key: str | None = None,
  action_key: str | None = None,
) -> Iterator[dict]:
  """The recorded episodes a ``--source`` names.

  Args:
    source: ``demos:DIR`` or ``rlds:DIR``.
    cameras: the policy's cameras.
    camera_map: ``{policy camera: source image key}``.
    rlds_iter_episodes: the RLDS reader (``vipro_jax.data.rlds.iter_episodes``; the caller
      imports it, in the main thread); needed for ``rlds:``.
    split, proprio_key, action_key: passed to the RLDS reader.

  Returns:
    An iterator of episodes as `steps_of` reads them.
  """
  kind, path = parse_source(source)
  if kind == "demos":
    return demo_episodes(path)
  if rlds_iter_episodes is None:
    raise ValueError("rlds: source given but no RLDS reader (vipro_jax.data.rlds) passed")
  keys = [dict(camera_map or {}).get(c, c) for c in cameras]
  return iter(
    rlds_iter_episodes(
      path, split=split, image_keys=keys, proprio_key=proprio_key, action_key=action_key
    )
  )


def replay(
  policy,
  episodes: Iterable[Mapping],
  hz: float,
  *,
  camera_map: Mapping[str, str] | None = None,
  max_steps: int | None = None,
  output: str | None = None,
  clock: Callable[[], float] = time.perf_counter,
  sleep: Callable[[float], None] = time.sleep,
) -> tuple[LoopReport, dict]:
  """Replays recorded episodes through ``policy`` at ``hz`` and (optionally) writes the actions.

  Args:
    policy: a `vipro_jax.deploy.Policy` (``act(images, proprio)``, ``cameras``).
    episodes: as `steps_of` reads them.
    hz: control rate.
    camera_map: ``{policy camera: source key}``.
    max_steps: stop after this many steps.
    output: ``*.npz`` or ``*.json`` path for the actions and per-step latencies (atomic).
    clock, sleep: as in `control_loop`.

  Returns:
    ``(report, summary)``; the summary adds the action MSE against the recorded actions where
    the source has them.
  """
  meta: dict[str, list] = {"episode": [], "step": [], "recorded": []}

  def act(obs):
    meta["episode"].append(obs["episode"])
    meta["step"].append(obs["step"])
    meta["recorded"].append(obs["recorded_action"])
    return policy.act(obs["images"], obs["proprio"])

  report = control_loop(
    act,
    steps_of(episodes, policy.cameras, camera_map),
    hz,
    clock=clock,
    sleep=sleep,
    max_steps=max_steps,
  )
  summary = report.summary()
  summary["episodes"] = len(set(meta["episode"]))
  recorded = meta["recorded"]
  if report.num_steps and all(r is not None for r in recorded):
    rec = np.stack(recorded).astype(np.float32)
    if rec.shape == report.actions.shape:
      summary["mse_vs_recorded"] = float(np.mean(np.square(report.actions - rec)))
  if output:
    write_actions(output, report, np.asarray(meta["episode"]), np.asarray(meta["step"]), summary)
  return report, summary


def write_actions(path: str, report: LoopReport, episode, step, summary: dict) -> str:
  """Writes actions, episode/step indices, latencies and missed flags atomically.

  Args:
    path: ``*.npz`` (arrays + ``summary_json``) or ``*.json``.
    report: the `LoopReport`.
    episode, step: int[N] indices of each action.
    summary: the run's summary.

  Returns:
    ``path``.
  """
  arrays = {
    "actions": report.actions.astype(np.float32),
    "episode": np.asarray(episode, np.int64),
    "step": np.asarray(step, np.int64),
    "latency_ms": (report.latency_s * 1e3).astype(np.float64),
    "missed": report.missed.astype(bool),
  }
  if path.endswith(".json"):
    atomic_io.write_json(
      path, {"summary": summary, **{k: v.tolist() for k, v in arrays.items()}}, indent=1
    )
  elif path.endswith(".npz"):

    def w(tmp):
      with open(tmp, "wb") as f:
        np.savez(f, summary_json=np.asarray(json.dumps(summary)), **arrays)

    atomic_io.write_with(path, w)
  else:
    raise ValueError(f"--output must end in .npz or .json, got {path!r}")
  return path
