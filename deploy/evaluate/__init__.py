"""``evaluate``: KITTI metrics of trajectories (and, later, checkpoints, the eval service, nightly)."""
