"""Trainer: PoseConvGRU training (single process now; Ray Train + DDP in a later issue)."""
