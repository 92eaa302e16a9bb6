"""Pre-training: the loop, state, checkpoints, sharding and export."""
