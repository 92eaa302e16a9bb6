r"""Exports the project's demonstrations (vipro_jax/data/demos.py) as an RLDS dataset.

  python -m data_prep.export_rlds --demos=DIR --output_dir=OUT [--suite=S [--task=T]] \
      [--name=vipro_demos] [--split=train] [--episodes_per_shard=100] [--overwrite] \
      [--file_format=array_record|tfrecord]

Every selected task's episodes (all tasks under DIR by default; they must share cameras, image
sizes and vector sizes) become one split of shards plus TFDS metadata, loadable with
``tfds.builder_from_directory(OUT)``: ArrayRecord (default) through ``as_data_source`` with no
TensorFlow, or ``--file_format=tfrecord`` for tf.data-based RLDS loaders (``as_dataset``). Step t
holds observation {<camera>: PNG frame, proprio, state} before action t, action, reward, discount
(1), is_first, is_last, is_terminal (recorded flags of imported demos, else False: simulated demos
end by time limit), language_instruction (the episode's language, else the task name with spaces)
and success; episode_metadata holds suite, task, episode_index, seed and file_path.
"""

from __future__ import annotations

import os
import shutil

import numpy as np
import tqdm
from absl import app, flags

from vipro_jax.data import demos as demo_io
from vipro_jax.data import rlds

FLAGS = flags.FLAGS


def define_flags() -> None:
  """The command line's flags (defined only when run as a program: other entry points that share
  a process define flags of the same names)."""
  flags.DEFINE_string("demos", None, "demos root (DIR/<suite>/<task>/manifest.json)")
  flags.DEFINE_string("output_dir", None, "RLDS dataset directory to write")
  flags.DEFINE_string("suite", None, "export only this suite")
  flags.DEFINE_string("task", None, "export only this task (with --suite)")
  flags.DEFINE_string("name", rlds.DEFAULT_NAME, "dataset name (shard prefix)")
  flags.DEFINE_string("split", "train", "split name")
  flags.DEFINE_integer("episodes_per_shard", 100, "episodes per ArrayRecord shard", lower_bound=1)
  flags.DEFINE_bool("overwrite", False, "replace an existing dataset in --output_dir")
  flags.DEFINE_enum(
    "file_format",
    "array_record",
    ["array_record", "tfrecord"],
    "array_record: read with no TensorFlow (as_data_source); tfrecord: for tf.data-based RLDS "
    "loaders (as_dataset), reading it here needs the rlds-tf extra",
  )


def find_tasks(root: str, suite: str | None = None, task: str | None = None) -> list[tuple]:
  """The (suite, task) pairs under a demos root that have a manifest, sorted.

  Args:
    root: the demos root.
    suite: only this suite.
    task: only this task.

  Returns:
    The pairs; FileNotFoundError when none match.
  """
  if task and not suite:
    raise ValueError("--task needs --suite")
  found = []
  if os.path.isdir(root):
    for s in sorted(os.listdir(root)):
      if suite and s != suite or not os.path.isdir(os.path.join(root, s)):
        continue
      for t in sorted(os.listdir(os.path.join(root, s))):
        if (not task or t == task) and demo_io.read_manifest(demo_io.task_dir(root, s, t)):
          found.append((s, t))
  if not found:
    sel = f" for {suite}/{task or '*'}" if suite else ""
    raise FileNotFoundError(f"{root}: no demos (DIR/<suite>/<task>/manifest.json){sel}")
  return found


def _language(man: dict, entry: dict, task: str) -> str:
  return entry.get("language") or man.get("language") or task.replace("-", " ").replace("_", " ")


def _episodes(root, tasks):
  for suite, task in tasks:
    tdir = demo_io.task_dir(root, suite, task)
    man = demo_io.read_manifest(tdir)
    for k, e in enumerate(man["episodes"]):
      path = os.path.join(tdir, e["file"])
      with np.load(path) as z:
        ep = {key: z[key] for key in z.files}
      T = len(ep["actions"])
      steps = np.arange(T)
      yield {
        "pixels": {c: ep[f"pixels_{c}"] for c in (man["cameras"] if man.get("pixels") else [])},
        "proprio": ep["proprio"],
        "state": ep["state"],
        "actions": ep["actions"],
        "rewards": ep["rewards"],
        "discounts": ep.get("discounts", np.ones(T, np.float32)),
        "is_first": ep.get("is_first", steps == 0),
        "is_last": ep.get("is_last", steps == T - 1),
        "is_terminal": ep.get("is_terminal", np.zeros(T, bool)),
        "success": ep["success"],
        "language": _language(man, e, task),
        "suite": suite,
        "task": task,
        "episode_index": k,
        "seed": int(e.get("seed", -1)),
        "file_path": f"{suite}/{task}/{e['file']}",
      }


def _shapes(root, suite, task) -> dict:
  """Cameras' (H, W) and the vector sizes of a task, from its first episode."""
  tdir = demo_io.task_dir(root, suite, task)
  man = demo_io.read_manifest(tdir)
  if not man["episodes"]:
    raise ValueError(f"{tdir}: manifest lists no episodes")
  with np.load(os.path.join(tdir, man["episodes"][0]["file"])) as z:
    cams = man["cameras"] if man.get("pixels") else []
    return {
      "cameras": {c: tuple(int(x) for x in z[f"pixels_{c}"].shape[1:3]) for c in cams},
      "proprio_dim": int(z["proprio"].shape[-1]),
      "state_dim": int(z["state"].shape[-1]),
      "action_dim": int(z["actions"].shape[-1]),
    }


def _layouts_message(demos: str, tasks: list[tuple], shapes: dict) -> str:
  """The error for tasks of several observation layouts: each layout's tasks and the flags that
  export them (one ``--suite`` where a layout is a whole suite, else ``--suite --task``)."""
  groups: dict[str, list[tuple]] = {}
  for st in tasks:
    groups.setdefault(repr(shapes[st]), []).append(st)
  options = []
  for layout, sts in groups.items():
    suites = sorted({s for s, _ in sts})
    if len(suites) == 1 and all(st in sts for st in tasks if st[0] == suites[0]):
      options.append(f"--suite={suites[0]} ({len(sts)} task(s), layout {layout})")
    else:
      options += [f"--suite={s} --task={t} (layout {layout})" for s, t in sts]
  return (
    f"{demos}: its demos have {len(groups)} observation layouts (cameras, image and vector "
    "sizes) and one RLDS dataset holds one; export each with its own --output_dir: "
    + "; ".join(options)
  )


def export(
  demos: str,
  output_dir: str,
  suite: str | None = None,
  task: str | None = None,
  name: str = rlds.DEFAULT_NAME,
  split: str = "train",
  episodes_per_shard: int = 100,
  overwrite: bool = False,
  progress: bool = True,
  file_format: str = "array_record",
) -> dict:
  """Writes the selected demos as one RLDS split.

  Args:
    demos: the demos root.
    output_dir: the dataset directory.
    suite, task: the selection (default: everything under `demos`).
    name: dataset name.
    split: split name.
    episodes_per_shard: shard size.
    overwrite: replace an existing dataset there (else an error).
    progress: show a tqdm bar.
    file_format: ``"array_record"`` (TF-free reading) or ``"tfrecord"`` (tf.data loaders).

  Returns:
    {"tasks": [(suite, task)], "num_episodes": int, "shard_lengths": [int]}.
  """
  tasks = find_tasks(demos, suite, task)
  shapes = {st: _shapes(demos, *st) for st in tasks}
  first = shapes[tasks[0]]
  if any(sh != first for sh in shapes.values()):
    raise ValueError(_layouts_message(demos, tasks, shapes))
  if os.path.exists(os.path.join(output_dir, "dataset_info.json")):
    if not overwrite:
      raise FileExistsError(f"{output_dir} already holds a dataset; pass --overwrite to replace it")
    shutil.rmtree(output_dir)
  n = sum(len(demo_io.read_manifest(demo_io.task_dir(demos, *st))["episodes"]) for st in tasks)
  features = rlds.features_spec(**first)
  bar = tqdm.tqdm(total=n, desc=f"export {name}", disable=not progress, unit="episode")
  lengths = rlds.write_dataset(
    output_dir,
    _episodes(demos, tasks),
    n,
    features,
    name=name,
    split=split,
    episodes_per_shard=episodes_per_shard,
    description=f"vipro-jax demonstrations: {', '.join('/'.join(st) for st in tasks)}",
    progress=bar.update,
    file_format=file_format,
  )
  bar.close()
  return {"tasks": tasks, "num_episodes": n, "shard_lengths": lengths}


def main(argv):
  del argv
  from vipro_jax import verbosity

  verbosity.quiet()
  if not FLAGS.demos or not FLAGS.output_dir:
    raise app.UsageError("--demos and --output_dir are required")
  res = export(
    FLAGS.demos,
    FLAGS.output_dir,
    suite=FLAGS.suite,
    task=FLAGS.task,
    name=FLAGS.name,
    split=FLAGS.split,
    episodes_per_shard=FLAGS.episodes_per_shard,
    overwrite=FLAGS.overwrite,
    file_format=FLAGS.file_format,
  )
  print(
    f"{res['num_episodes']} episodes of {len(res['tasks'])} task(s) -> {FLAGS.output_dir} "
    f"({len(res['shard_lengths'])} shard(s))"
  )


if __name__ == "__main__":
  define_flags()
  from vipro_jax import cli

  cli.run(main)
