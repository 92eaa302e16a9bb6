r"""Where an open-loop MJX replay parts ways with native MuJoCo on the same scene: the expert's
actions of one seed stepped on both backends side by side, the state difference per env step.

  python -m experiments.investigations.mjx_replay_drift [--task=bin-picking] [--seed=0] \
      [--steps=40] [--recipe=iterations=50,ls_iterations=50]
  JAX_ENABLE_X64=1 python -m experiments.investigations.mjx_replay_drift ...   # MJX in float64

Prints, every few env steps, both rewards, the largest absolute state difference and the state
index where it is, then the Pearson r of the two reward series.
"""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

# Its flags include --recipe (changes on both backends), used here too.
from experiments.investigations import mjx_scene_parity as parity  # noqa: E402

FLAGS = flags.FLAGS
flags.DEFINE_string("task", "bin-picking", "MetaWorld task")
flags.DEFINE_integer("seed", 0, "reset seed")
flags.DEFINE_integer("steps", 40, "env steps replayed")
flags.DEFINE_integer("every", 5, "print every N env steps (and the first 5)")


def main(argv):
  """Replays and prints (see the module docstring).

  Args:
    argv: unused.
  """
  del argv
  import jax  # pylint: disable=import-outside-toplevel

  from vipro_jax import envs  # pylint: disable=import-outside-toplevel

  if FLAGS.steps < 1:
    raise app.UsageError(f"--steps must be >= 1, got {FLAGS.steps}")
  if FLAGS.recipe:
    print(json.dumps({"recipe_changes": parity.change_recipes("metaworld", FLAGS.recipe)}))
  scene = parity.expert_episodes("metaworld", FLAGS.task, [FLAGS.seed], True)
  actions = scene["actions"][:, : FLAGS.steps]
  nat = envs.make("metaworld", FLAGS.task, num_envs=1, render=False, core_kwargs={"for_mjx": True})
  mjx = envs.make("metaworld", FLAGS.task, num_envs=1, render=False, backend="mjx")
  o_n, o_m = nat.reset([FLAGS.seed]), mjx.reset([FLAGS.seed])
  print(
    f"x64={bool(jax.config.jax_enable_x64)}; reset: max |state diff| "
    f"{float(np.abs(o_n['state'] - o_m['state']).max()):.2e}"
  )
  r_n, r_m = [], []
  for t in range(actions.shape[1]):
    o_n, rn, _, _ = nat.step(actions[:, t])
    o_m, rm, _, _ = mjx.step(actions[:, t])
    r_n.append(float(rn[0]))
    r_m.append(float(rm[0]))
    d = np.abs(o_n["state"] - o_m["state"])[0]
    if t < 5 or t % FLAGS.every == 0:
      print(
        f"step {t}: reward native {r_n[-1]:.6f} mjx {r_m[-1]:.6f}; max |state diff| "
        f"{float(d.max()):.2e} at index {int(d.argmax())}"
      )
  nat.close()
  mjx.close()
  print(
    f"reward Pearson r over {len(r_n)} steps: {parity.pearson(np.array(r_n), np.array(r_m)):.4f}"
  )


if __name__ == "__main__":
  app.run(main)
