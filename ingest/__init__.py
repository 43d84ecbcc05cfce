"""Ingest: source readers (KITTI odometry layout, MCAP logs, the synthetic world) -> clip store."""
