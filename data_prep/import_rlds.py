r"""Imports an RLDS dataset into the project's demonstration format (vipro_jax/data/demos.py).

  python -m data_prep.import_rlds --builder_dir=DIR [--split=train] [--image_keys=a,b] \
      [--proprio_key=K[,K2]] [--action_key=K[,K2]] [--language_key=K] [--state_key=K] \
      --output_dir=DEMOS [--suite=rlds] [--task=<dataset name>] [--max_episodes=0] [--nocompress]

Episode i of the split becomes DEMOS/<suite>/<task>/episode_<i>.npz with ``pixels_<camera>``
(camera = last part of each image key), ``proprio``, ``actions``, ``state`` (``--state_key``,
default ``observation/state`` when present, else the proprio), ``rewards`` (step ``reward``, else
0), ``success`` (step ``success``, else ``reward > 0``, else False; the manifest records which),
the RLDS flags ``is_first``/``is_last``/``is_terminal``, ``discounts`` when present and ``language``;
the manifest lists every episode with its length, source index and language. Keys default to what
`data_prep.export_rlds` writes (see `vipro_jax.data.rlds.resolve_keys`). The manifest is rewritten
atomically after each episode: an interrupted import resumes at the next episode, a finished one is
skipped, and a directory imported with other settings is an error.
"""

from __future__ import annotations

import os

import numpy as np
import tqdm
from absl import app, flags, logging

from vipro_jax.data import demos as demo_io
from vipro_jax.data import rlds

FLAGS = flags.FLAGS


def define_flags() -> None:
  """The command line's flags (defined only when run as a program: other entry points that share
  a process define flags of the same names)."""
  flags.DEFINE_string("builder_dir", None, "TFDS dataset directory (holds dataset_info.json)")
  flags.DEFINE_string("split", "train", "split to import")
  flags.DEFINE_list(
    "image_keys", None, "camera image keys (default: every RGB observation Image; '': none)"
  )
  flags.DEFINE_list("proprio_key", None, "proprio key(s), concatenated (default: proprio or state)")
  flags.DEFINE_list("action_key", None, "action key(s), concatenated (default: action)")
  flags.DEFINE_string("language_key", None, "language key (default: language_instruction if any)")
  flags.DEFINE_string("state_key", None, "state key (default: observation/state, else the proprio)")
  flags.DEFINE_string("output_dir", None, "demos root (DEMOS/<suite>/<task>/...)")
  flags.DEFINE_string("suite", "rlds", "suite name of the imported demos")
  flags.DEFINE_string("task", None, "task name of the imported demos (default: the dataset's name)")
  flags.DEFINE_integer(
    "max_episodes", 0, "import only the first N episodes (0: all)", lower_bound=0
  )
  flags.DEFINE_bool(
    "compress", True, "np.savez_compressed episodes (--nocompress: faster, larger files)"
  )


def import_dataset(
  builder_dir: str,
  output_dir: str,
  split: str = "train",
  image_keys=None,
  proprio_key=None,
  action_key=None,
  language_key: str | None = None,
  state_key: str | None = None,
  suite: str = "rlds",
  task: str | None = None,
  max_episodes: int = 0,
  progress: bool = True,
  compress: bool = True,
) -> dict:
  """Imports (or resumes importing) one split; returns the final manifest.

  Args:
    builder_dir: the TFDS dataset directory.
    output_dir: the demos root.
    split: the split.
    image_keys, proprio_key, action_key, language_key: as for `rlds.iter_episodes`.
    state_key: step key of ``state`` (default ``observation/state`` when present, else proprio).
    suite, task: where the demos go (task default: the dataset's name).
    max_episodes: import only the first N episodes (0: all).
    progress: show a tqdm bar.
    compress: write episodes with ``np.savez_compressed`` (zlib dominates the import's time).

  Returns:
    The manifest dict.
  """
  builder = rlds.load_builder(builder_dir)
  keys = rlds.resolve_keys(builder, image_keys, proprio_key, action_key, language_key, state_key)
  steps = keys["steps"]
  if state_key:
    state = rlds.find_step_key(builder, state_key, "state")
  else:
    state = "observation/state" if "observation/state" in steps else None
  success_from = "success" if "success" in steps else "reward>0" if "reward" in steps else "none"
  task = task or builder.info.name
  if split not in builder.info.splits:
    raise ValueError(f"{builder_dir}: no split {split!r}; splits: {list(builder.info.splits)}")
  total = int(builder.info.splits[split].num_examples)
  target = total if max_episodes <= 0 else min(total, int(max_episodes))
  cams = list(keys["cameras"])
  shapes = {c: list(steps[p].shape[:2]) for c, p in keys["cameras"].items()}
  hw = {tuple(s) for s in shapes.values()}
  image_size = next(iter(hw))[0] if len(hw) == 1 and all(h == w for h, w in hw) else None
  source = {
    "builder_dir": os.path.abspath(os.path.expanduser(builder_dir)),
    "name": builder.info.name,
    "version": str(builder.info.version),
    "split": split,
    "num_episodes": total,
    "keys": {
      "images": keys["cameras"],
      "proprio": keys["proprio"],
      "actions": keys["actions"],
      "language": keys["language"],
      "state": state,
    },
  }
  tdir = demo_io.task_dir(output_dir, suite, task)
  man_path = os.path.join(tdir, demo_io.MANIFEST)
  man = demo_io.read_manifest(tdir)
  if man is not None:
    demo_io.check_resume(man, suite=suite, task=task, cameras=cams, source=source)
    man["num_demos"] = max(int(man["num_demos"]), target)
    if len(man["episodes"]) >= target:
      logging.info("%s/%s: %d episodes already imported", suite, task, len(man["episodes"]))
      return man
  else:
    man = demo_io.new_manifest(suite, task, -1, target, cams, image_size or 0, bool(cams), 0)
    man.update(source=source, image_shapes=shapes, success_from=success_from, imported=True)
  bar = tqdm.tqdm(
    total=target, initial=len(man["episodes"]), desc=f"{suite}/{task}", disable=not progress
  )
  it = rlds.iter_episodes(
    builder_dir, split, image_keys, proprio_key, action_key, language_key,
    start=len(man["episodes"]),
  )  # fmt: skip
  for ep in it:
    k = len(man["episodes"])
    if k >= target:
      break
    T = len(ep["actions"])
    zeros = np.zeros(T, bool)
    rewards = ep["rewards"] if ep["rewards"] is not None else np.zeros(T, np.float32)
    if success_from == "success":
      success = ep["steps"]["success"].astype(bool)
    else:
      success = rewards > 0 if success_from == "reward>0" else zeros
    out = {f"pixels_{c}": v for c, v in ep["images"].items()}
    out.update(
      proprio=ep["proprio"],
      state=ep["steps"][state].astype(np.float32).reshape(T, -1) if state else ep["proprio"],
      actions=ep["actions"],
      rewards=rewards,
      success=success,
      is_first=ep["is_first"] if ep["is_first"] is not None else np.arange(T) == 0,
      is_last=ep["is_last"] if ep["is_last"] is not None else np.arange(T) == T - 1,
      is_terminal=ep["is_terminal"] if ep["is_terminal"] is not None else zeros,
    )
    if ep["discounts"] is not None:
      out["discounts"] = ep["discounts"]
    if ep["language"] is not None:
      out["language"] = np.array(ep["language"])
    demo_io.write_episode(os.path.join(tdir, demo_io.episode_file(k)), out, compress=compress)
    man["episodes"].append(
      {
        "file": demo_io.episode_file(k),
        "seed": -1,
        "source_index": int(ep["index"]),
        "length": T,
        "success": bool(success.any()),
        "language": ep["language"],
      }
    )
    man["horizon"] = max(int(man["horizon"]), T)
    man["attempts"] = len(man["episodes"])
    man["complete"] = len(man["episodes"]) >= target
    demo_io.write_manifest(man_path, man)
    bar.update(1)
  bar.close()
  man["complete"] = len(man["episodes"]) >= target
  demo_io.write_manifest(man_path, man)
  return man


def main(argv):
  del argv
  from vipro_jax import verbosity

  verbosity.quiet()  # absl's and TFDS's INFO lines come back with --verbosity=1
  if not FLAGS.builder_dir or not FLAGS.output_dir:
    raise app.UsageError("--builder_dir and --output_dir are required")
  man = import_dataset(
    FLAGS.builder_dir,
    FLAGS.output_dir,
    split=FLAGS.split,
    image_keys=FLAGS.image_keys,
    proprio_key=FLAGS.proprio_key,
    action_key=FLAGS.action_key,
    language_key=FLAGS.language_key,
    state_key=FLAGS.state_key,
    suite=FLAGS.suite,
    task=FLAGS.task,
    max_episodes=FLAGS.max_episodes,
    compress=FLAGS.compress,
  )
  lengths = [e["length"] for e in man["episodes"]]
  print(
    f"{man['suite']}/{man['task']}: {len(lengths)} episodes, cameras {man['cameras']}, "
    f"lengths {min(lengths, default=0)}..{max(lengths, default=0)}, "
    f"-> {demo_io.task_dir(FLAGS.output_dir, man['suite'], man['task'])}"
  )


if __name__ == "__main__":
  define_flags()
  from vipro_jax import cli

  cli.run(main)
