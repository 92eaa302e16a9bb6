"""Offline evaluation of frozen encoders on recorded demonstrations (docs/offline_evaluation.md).
``--config=experiments/configs/eval_offline.py:VARIANT``.

Per cell (encoder x demo set x camera x N x seed): the protocol's BC (the ``bc`` section: head,
input BatchNorm, Adam, batch, steps as in ``eval_bc``'s paper variant) trained on N episodes of
``demo_dir/SUITE/TASK``, scored on held-out episodes by action MSE and per-dimension R^2.

Variants:
- ``default`` (also ``paper``): the paper's real-robot scale: 30 demonstrations per task, of which
  5 are held out (split seed 0) and N in {5, 10, 25} train; seeds {100, 125, 150}; 256 px frames;
  BC 20,000 steps, batch 32, Adam 1e-3, held-out error every 1,000 steps.
- ``tiny``: a minute on 2 CPU cores: N in {2, 4}, 2 held out, seeds {100, 125}, 32 px frames,
  BC 200 steps evaluated every 100.

Set ``--config.demo_dir=DIR --config.datasets=SUITE/TASK[,SUITE/TASK]`` (folders of DIR, e.g. what
``data_prep.import_rlds`` wrote) and optionally ``--config.cameras=CAM[,CAM]`` (default: every
camera of the manifest) and ``--config.image_size`` (the frames' size; checked against the
manifest).
"""

import ml_collections

from experiments.configs import eval_bc


def get_config(variant: str = "default") -> ml_collections.ConfigDict:
  """The offline-evaluation config of one variant.

  Args:
    variant: "default" (= "paper") or "tiny" (see the module docstring).

  Returns:
    The ConfigDict; ValueError on an unknown variant.
  """
  c = ml_collections.ConfigDict()
  c.method = "offline"
  c.variant = variant
  c.demo_dir = "demos"
  c.datasets = ""  # "SUITE/TASK,...": demo sets under demo_dir
  c.cameras = ""  # "" = every camera of each demo set's manifest
  c.seeds = (100, 125, 150)
  c.demos = (5, 10, 25)
  c.image_size = 256
  c.encoders = ""  # "LABEL=SPEC,..." (besides --encoder)
  c.official = ""
  c.encoder_seed = 0  # scratch:ARCH initialisation
  c.allow_torchscript = False
  c.feature_cache_dir = ""  # default WORKDIR/features
  c.embed_batch_size = 32
  c.encoder_forward = "deployed"  # or "plain" (experiments/configs/eval_bc.py)
  c.vmap_seeds = True
  c.bc = eval_bc.bc_section()  # the protocol's BC, unchanged
  c.heldout = ml_collections.ConfigDict(dict(num_episodes=5, split_seed=0))
  if variant in ("default", "paper"):
    pass
  elif variant == "tiny":
    c.seeds = (100, 125)
    c.demos = (2, 4)
    c.image_size = 32
    c.embed_batch_size = 16
    c.heldout.num_episodes = 2
    c.bc.update(num_steps=200, eval_every=100, pad_to_demos=4)  # one compile for both N
  else:
    raise ValueError(f"eval_offline: unknown variant {variant!r}; valid: default, paper, tiny")
  return c
