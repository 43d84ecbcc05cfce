"""Core of PoseConvGRU: model, SE(3) geometry, metrics, cameras and the clip-store format.

`core` imports only the standard library, numpy, scipy, pyarrow, torch and OpenCV (``cv2``:
frame decoding in ``core.store.codec`` and resampling into the model's camera in
``core.camera``), never `ingest`, `trainer` or `deploy`, Ray or a source format's library
(tests/test_layering.py holds it to that).
"""
