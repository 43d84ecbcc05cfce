"""Core of PoseConvGRU: model, SE(3) geometry, metrics and the clip-store format.

`core` imports only numpy, scipy, pyarrow and torch, never `ingest`, `trainer` or `deploy`.
"""
