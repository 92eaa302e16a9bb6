"""BC evaluation of frozen encoders (docs/protocol.md).
``--config=experiments/configs/eval_bc.py:VARIANT``.

Variants:
- ``paper``: the full protocol: MetaWorld {assembly, bin-picking, button-press-topdown, drawer-open,
  hammer} x {top_cap2, left_cap2, right_cap2} and Kitchen {knob1_on, light_on, sdoor_open,
  ldoor_open, micro_open} x {left, right} views; seeds {100, 125, 150}; demos {5, 10, 25}; 256 px
  renders -> resize 256 -> crop 224; BC 20,000 steps, batch 32, Adam 1e-3, evaluation every 1,000
  steps on 50 episodes (mean action), best success kept.
- ``tiny``: minutes on 2 CPU cores: drawer-open (top_cap2) and knob1_on (one view), seeds {100, 125},
  5 demos, 64 px, 400 steps evaluated every 200 on 4 episodes capped at 120 steps (the expert
  opens the drawer at steps 86-90; the kitchen's own horizon, 50, ends its episodes: its expert
  turns the knob by step 31), so a working pipeline can score.
- ``quickstart``: what ``experiments.quickstart`` runs: drawer-open (top_cap2) and ldoor_open
  (left_cap2), seed 100, 5 demos at 64 px, 1,000 BC steps evaluated once on 50 episodes
  (MetaWorld capped at 120 steps).
- ``state``: the no-vision control: BC on the true state (no encoder), 25 demos, the paper's
  training, drawer-open + button-press-topdown + one kitchen task.
- ``state_tiny``: the same, smaller (fast test).
- ``official``: Table VI: the paper protocol over the official encoders listed by path,
  ``--config.official="IN-sup=/ckpt/resnet50.pth,MDETR=/ckpt/mdetr.pth,CLIP=/ckpt/RN50.pt,
  MAE=/ckpt/mae_base.pth,MVP=/ckpt/mvp_large.pth,MoCo-v3=/ckpt/r-50-1000ep.pth.tar"`` (rows of
  ``vipro_jax.convert.OFFICIAL_ENCODERS``; CLIP's TorchScript file also needs
  ``--config.allow_torchscript=True``).

Common overrides: ``--config.demo_dir``, ``--config.eval.num_envs`` (0: every episode of an
evaluation in flight at once, e.g. 3 seeds x 50 on a many-core host), ``--config.feature_cache_dir``.
"""

import ml_collections


def _suites(mw_tasks, mw_cams, k_tasks, k_cams):
  s = ml_collections.ConfigDict()
  if mw_tasks:
    s.metaworld = ml_collections.ConfigDict({"tasks": tuple(mw_tasks), "cameras": tuple(mw_cams)})
  if k_tasks:
    s.kitchen = ml_collections.ConfigDict({"tasks": tuple(k_tasks), "cameras": tuple(k_cams)})
  return s


def bc_section() -> ml_collections.ConfigDict:
  """The protocol's BC hyper-parameters (also what offline evaluation trains).

  Returns:
    The ``bc`` ConfigDict.
  """
  return ml_collections.ConfigDict(
    dict(
      hidden=(256, 256),
      learning_rate=1e-3,
      batch_size=32,
      num_steps=20_000,
      eval_every=1_000,
      last_layer_scale=1e-2,
      bn_momentum=0.1,
      bn_eps=1e-5,
      scan_unroll=1,
      pad_to_demos=25,
    )
  )


def base(method: str = "bc") -> ml_collections.ConfigDict:
  """The paper's evaluation settings shared by the BC and PPO configs.

  Args:
    method: the policy learner, "bc" or "ppo" (stored as ``config.method``).

  Returns:
    The ConfigDict of the "paper" variant (every task and camera, seeds, demo counts, BC and
    evaluation settings).
  """
  c = ml_collections.ConfigDict()
  c.method = method
  c.variant = "paper"
  c.demo_dir = "demos"
  # cameras () = every camera of the suite (vipro_jax.envs.list_cameras)
  # Every task and camera of the suites' numpy cores (the one place those lists live).
  from vipro_jax.envs import suites

  c.suites = _suites(
    suites.list_tasks("metaworld"),
    suites.list_cameras("metaworld"),
    suites.list_tasks("kitchen"),
    [],
  )
  c.only_suites = ""  # "kitchen": restrict the sweep (comma list; "" = every suite above)
  c.only_tasks = ""  # likewise for tasks
  c.seeds = (100, 125, 150)
  c.demos = (5, 10, 25)
  c.image_size = 256
  # > 0: visual-only meshes drawn with vertices merged in cubes of this side (metres): faster
  # software renders at small sizes (vipro_jax.envs.rendering.simplify_visual_meshes); the demos
  # must be made with the same value. 0 = the models' meshes as they are (the paper's setting).
  c.render_mesh_cell = 0.0
  c.encoders = ""  # "LABEL=SPEC,..." (besides --encoder)
  c.official = ""  # "ROW=PATH,..." (Table VI)
  c.use_state = False
  c.encoder_seed = 0  # scratch:ARCH initialisation
  c.allow_torchscript = False
  c.feature_cache_dir = ""  # default WORKDIR/features
  c.embed_batch_size = 32
  # "deployed": demo features and rollouts encode through vipro_jax.deploy's forward (BatchNorm
  # folded for ResNets; on a CPU XLA's own kernels, Winograd 3x3s); "plain": the model's own.
  c.encoder_forward = "deployed"
  c.vmap_seeds = True  # the seeds of a setting train in one vmap and share an env batch
  c.bc = bc_section()
  c.eval = ml_collections.ConfigDict(
    dict(num_episodes=50, num_envs=50, pipeline=True, max_steps=0, workers="threads")
  )
  return c


def get_config(variant: str = "paper") -> ml_collections.ConfigDict:
  """The BC evaluation config of one variant.

  Args:
    variant: one of "paper", "tiny", "quickstart", "state", "state_tiny", "official" (see the module docstring).

  Returns:
    The ConfigDict; ValueError on an unknown variant.
  """
  c = base("bc")
  c.variant = variant
  if variant == "paper":
    pass
  elif variant == "tiny":
    c.suites = _suites(["drawer-open"], ["top_cap2"], ["knob1_on"], ["left_cap2"])
    c.seeds = (100, 125)
    c.demos = (5,)
    c.image_size = 64
    c.embed_batch_size = 50
    c.bc.update(num_steps=400, eval_every=200, pad_to_demos=0)
    # Success is the flag at an episode's last step: the cap must leave the expert time to
    # succeed (tests/test_smoke_configs.py replays it through the same rollout code).
    c.eval.update(num_episodes=4, num_envs=8, max_steps=120)
  elif variant == "quickstart":
    # experiments.quickstart: one task per suite, one view, 5 demos rendered at 64 px (the
    # encoders trained there at 48 px see 56 px centre crops); BC 1,000 steps evaluated once, at
    # the end, on the protocol's 50 episodes in one env round (two pipelined groups of 25 slots,
    # rendered in worker processes: rendering is most of the evaluation's time); MetaWorld
    # episodes capped at 120 steps (its expert opens the drawer by step ~90).
    c.suites = _suites(["drawer-open"], ["top_cap2"], ["ldoor_open"], ["left_cap2"])
    c.seeds = (100,)
    c.demos = (5,)
    c.image_size = 64
    c.render_mesh_cell = 0.008  # halves a 64 px kitchen frame's render time (1 px ~ 1 cm)
    c.embed_batch_size = 100
    c.bc.update(num_steps=1000, eval_every=1000, pad_to_demos=0)
    c.eval.update(num_episodes=50, num_envs=50, max_steps=120, workers="processes")
  elif variant in ("state", "state_tiny"):
    c.use_state = True
    # The camera does not matter without vision: one per suite.
    c.suites = _suites(
      ["drawer-open", "button-press-topdown"], ["top_cap2"], ["knob1_on"], ["left_cap2"]
    )
    c.demos = (25,)
    if variant == "state_tiny":
      c.seeds = (100,)
      c.bc.update(num_steps=2000, eval_every=1000)
      c.eval.update(num_episodes=10, num_envs=10)
  elif variant == "official":
    c.official = ""
  else:
    raise ValueError(
      f"eval_bc: unknown variant {variant!r}; valid: paper, tiny, quickstart, state, state_tiny, official"
    )
  return c
