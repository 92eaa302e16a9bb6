"""vipro-jax: visual pre-training for robot manipulation (Vi-PRoM) in JAX/Flax.

Sub-packages: models, losses, augment, data, train, methods, convert, envs, policies, evaluation.
"""

__version__ = "0.1.0"
