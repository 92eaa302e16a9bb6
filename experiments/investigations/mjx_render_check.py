"""Can MJX render MetaWorld's R3M camera on device (MuJoCo Warp's renderer, CPU), and how close to
MuJoCo's native renderer is the image? Times jit(render) at each batch size and prints PSNR.

The state is drawer-open after a seeded reset and `--warm_steps` of metaworld's expert on the
native model (the MJX-adapted one, used by both renderers). Run with a venv that has warp-lang:
``python -m experiments.investigations.mjx_render_check --out=render.json``.
"""

from __future__ import annotations

import inspect
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np
from absl import app, flags

_CAMERA = flags.DEFINE_string("camera", "top_cap2", "camera to render")
_SIZE = flags.DEFINE_integer("size", 64, "square image side, pixels")
_BATCHES = flags.DEFINE_list("batches", ["1", "4"], "worlds per render call (vmap)")
_TEXTURES = flags.DEFINE_list("textures", ["1", "0"], "use_textures settings to try")
_WARM = flags.DEFINE_integer("warm_steps", 60, "expert env steps before the rendered state")
_REPS = flags.DEFINE_integer("reps", 3, "timed calls (median reported)")
_PNG = flags.DEFINE_string("png_dir", "", "write native and device images here (optional)")
_NO_MULTICCD = flags.DEFINE_bool(
  "no_multiccd",
  False,
  "disable MULTICCD and NATIVECCD before put_model (mujoco-mjx 3.11 warp refuses them with margins)",
)
_OUT = flags.DEFINE_string("out", "mjx_render_check.json", "result JSON")

TASK = "drawer-open"


def psnr(a: np.ndarray, b: np.ndarray) -> float:
  """PSNR in dB of two uint8 images.

  Args:
    a: uint8[..., 3].
    b: same shape.

  Returns:
    The PSNR (inf when equal).
  """
  mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
  return float("inf") if mse == 0 else float(10 * np.log10(255.0**2 / mse))


def _state():
  import mujoco
  from metaworld.policies import ENV_POLICY_MAP

  from vipro_jax.envs.metaworld import core as mw

  model = mw.build_spec(TASK, for_mjx=True).compile()
  data = mujoco.MjData(model)
  task = mw.MetaWorldTask(TASK, for_mjx=True)
  task.bind(model, data)
  task.reset(model, data, 0)
  policy = ENV_POLICY_MAP[f"{TASK}-v3"]()
  for _ in range(_WARM.value):
    task.set_action(model, data, np.clip(policy.get_action(task.raw_obs), -1.0, 1.0))
    mujoco.mj_step(model, data, nstep=task.env.frame_skip)
    task.post_step(model, data)
  mujoco.mj_forward(model, data)
  return model, data


def main(argv):
  del argv
  import jax
  import jax.numpy as jnp
  import mujoco
  from mujoco import mjx

  from vipro_jax.envs import rendering

  model, data = _state()
  cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, _CAMERA.value)
  s = _SIZE.value
  br = rendering.BatchRenderer(model, s, [_CAMERA.value])
  native = br.render([data])[_CAMERA.value][0]
  native_ms = []
  for _ in range(_REPS.value):
    t = time.perf_counter()
    br.render([data])
    native_ms.append(1e3 * (time.perf_counter() - t))
  br.close()
  result = {
    "mujoco": mujoco.__version__,
    "python": sys.executable,
    "camera": _CAMERA.value,
    "size": s,
    "uptime_start": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
    "native_ms_per_frame": round(statistics.median(native_ms), 2),
    "rows": [],
  }
  if _NO_MULTICCD.value:
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_NATIVECCD)
  result["multiccd_cleared"] = _NO_MULTICCD.value
  mx = mjx.put_model(model, impl="warp")
  d1 = mjx.put_data(model, data, impl="warp")
  import mujoco.mjx.third_party.mujoco_warp as mujoco_warp

  accepted = set(inspect.signature(mujoco_warp.create_render_context).parameters)
  for tex in [bool(int(x)) for x in _TEXTURES.value]:
    for b in [int(x) for x in _BATCHES.value]:
      kw = dict(cam_res=(s, s), render_rgb=True, render_depth=False, use_textures=tex)
      if "cam_active" in accepted:
        kw["cam_active"] = [i == cam for i in range(model.ncam)]  # 3.11 wants one bool per camera
      row = {"batch": b, "use_textures": tex, "kwargs": sorted(kw)}
      try:
        rc = mjx.create_render_context(model, nworld=b, **kw)
        # get_rgb indexes the context's cameras: all of the model's (3.11) or the active ones (4.2).
        idx = cam if len(rc.rgb_adr.numpy()) == model.ncam else 0
        ctx = rc.pytree()

        def frame(d, ctx=ctx, idx=idx):
          d = mjx.forward(mx, d)
          # mujoco-mjx 3.11 returns (rgb, depth), 4.2 (rgb, depth, data).
          rgb = mjx.render(mx, d, ctx)[0]
          return mjx.get_rgb(ctx, idx, rgb)

        db = d1
        if b > 1:
          db = jax.vmap(
            lambda x, b=b: mjx.put_data(
              model, data, impl="warp", dummy_arg_for_batching=x, naconmax=64 * b, njmax=256
            )
          )(jnp.zeros(b))
        fn = jax.jit(jax.vmap(frame)) if b > 1 else jax.jit(frame)
        t = time.perf_counter()
        out = jax.block_until_ready(fn(db))
        row["compile_and_first_call_s"] = round(time.perf_counter() - t, 2)
        times = []
        for _ in range(_REPS.value):
          t = time.perf_counter()
          out = jax.block_until_ready(fn(db))
          times.append(time.perf_counter() - t)
        img = np.asarray(out).reshape(-1, s, s, 3)
        img8 = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
        row["shape"] = list(np.asarray(out).shape)
        row["ms_per_call"] = round(1e3 * statistics.median(times), 1)
        row["ms_per_frame"] = round(1e3 * statistics.median(times) / b, 1)
        row["worlds_equal"] = bool(all(np.array_equal(img8[0], x) for x in img8))
        row["psnr_db"] = round(psnr(img8[0], native), 2)
        row["psnr_db_flipped"] = round(psnr(img8[0][::-1], native), 2)
        row["mean_abs_diff"] = round(float(np.abs(img8[0].astype(float) - native).mean()), 2)
        row["loadavg_1m"] = round(os.getloadavg()[0], 2)
        if _PNG.value:
          import cv2

          os.makedirs(_PNG.value, exist_ok=True)
          pair = np.concatenate([native, img8[0]], axis=1)[..., ::-1]
          cv2.imwrite(os.path.join(_PNG.value, f"{mujoco.__version__}_tex{int(tex)}.png"), pair)
      except Exception as e:  # noqa: BLE001  (recorded: the question is whether it works)
        row["error"] = f"{type(e).__name__}: {e}"[:500]
      result["rows"].append(row)
      print(json.dumps(row), flush=True)
  result["uptime_end"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
  with open(_OUT.value, "w") as f:
    json.dump(result, f, indent=1)
  print(f"wrote {_OUT.value}")


if __name__ == "__main__":
  app.run(main)
