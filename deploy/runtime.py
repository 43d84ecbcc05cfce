"""Runners: the step network (deploy.streaming) on eager PyTorch, TorchScript or ONNX Runtime
(or any runtime an export format of ``deploy.formats`` names).

Every runner keeps the recurrent state between calls::

    runner = open_model("demo-out/model")      # a package directory, or a checkpoint directory
    runner.reset()                              # zero state: a new sequence
    pose6 = runner.step(prev_rgb, cur_rgb)      # (H, W, 3) uint8 at runner.input_size -> (6,)

``raw(*arrays)`` is the network call itself (numpy in, numpy out, state passed explicitly), used
by the export check and the benchmark.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from core.camera import Pinhole
from deploy import formats
from deploy.package import MANIFEST, PackageError, model_version, read_package


class Runner:
    """Base: state handling around ``raw``. ``state_shapes``: one shape per ConvGRU cell."""

    runtime = "?"

    def __init__(self, state_shapes: list[tuple[int, ...]]) -> None:
        self.state_shapes = [tuple(s) for s in state_shapes]
        self.reset()

    def reset(self) -> None:
        """Zero state: the next step starts a new sequence (or a new window)."""
        self.state = [np.zeros(s, np.float32) for s in self.state_shapes]

    def step(self, prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
        """Pose (6,) float64 of ``cur`` in ``prev``'s frame; advances the state."""
        out = self.raw(prev[None], cur[None], *self.state)
        self.state = list(out[1:])
        return np.asarray(out[0][0], dtype=np.float64)

    def raw(self, *arrays: np.ndarray) -> list[np.ndarray]:
        raise NotImplementedError


class TorchRunner(Runner):
    """An ``nn.Module`` or a TorchScript module with the StepModule signature."""

    def __init__(self, module, state_shapes, runtime: str) -> None:
        self.module = module
        self.runtime = runtime
        super().__init__(state_shapes)

    @torch.inference_mode()
    def raw(self, *arrays: np.ndarray) -> list[np.ndarray]:
        out = self.module(*(torch.from_numpy(np.ascontiguousarray(a)) for a in arrays))
        return [t.numpy() for t in out]


class OnnxRunner(Runner):
    """An ONNX Runtime session (CPU, or CUDA when onnxruntime-gpu sees a GPU)."""

    runtime = "onnx"

    def __init__(self, path: str | Path, state_shapes, threads: int | None = None) -> None:
        try:
            import onnxruntime as ort
        except ImportError:
            raise PackageError(
                "this package is ONNX and onnxruntime is not installed: pip install onnxruntime"
            ) from None
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
        providers = [
            p
            for p in ("CUDAExecutionProvider", "CPUExecutionProvider")
            if p in ort.get_available_providers()
        ]
        self.session = ort.InferenceSession(str(path), opts, providers=providers)
        self.inputs = [i.name for i in self.session.get_inputs()]
        super().__init__(state_shapes)

    def raw(self, *arrays: np.ndarray) -> list[np.ndarray]:
        return self.session.run(None, dict(zip(self.inputs, arrays, strict=True)))


def load_torchscript(path: str | Path, state_shapes, threads: int | None = None) -> TorchRunner:
    """The ``torchscript`` format's runner (``threads`` is ONNX Runtime's; torch keeps its own)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit still loads it
        module = torch.jit.load(str(path), map_location="cpu")
    return TorchRunner(module, state_shapes, "torchscript")


def load_runner(runtime: str, path: str | Path, state_shapes, threads: int | None = None) -> Runner:
    """A runner for a network file of export format ``runtime`` (``deploy.formats``; an unknown
    one is a :class:`PackageError` naming the known ones)."""
    return formats.get(runtime).runner(Path(path), state_shapes, threads)


@dataclass
class OpenedModel:
    """A runner and what streaming needs to know about the model it runs."""

    runner: Runner
    input_size: tuple[int, int]
    """(width, height) the frames are resized to."""
    reset_every: int
    """Pairs per training clip: the default state-reset period."""
    source: str
    """Where the model came from (package or checkpoint directory)."""
    version: str
    info: dict = field(default_factory=dict)
    camera: Pinhole | None = None
    """The model's canonical camera (at ``input_size``) every frame is resampled into."""

    def __post_init__(self) -> None:
        if self.camera is None:
            self.camera = Pinhole.kitti(*self.input_size)


def open_model(path: str | Path, threads: int | None = None) -> OpenedModel:
    """``path``: a package from ``deploy export`` (any format), or a checkpoint directory
    (``RUN_DIR/epoch_NNNN``, run eagerly in PyTorch); either may be a URI (s3://...): a package
    is downloaded first, a checkpoint read where it is."""
    from trainer import checkpoint as ckpt

    if ckpt.is_uri(path):
        if ckpt.exists(ckpt.join(str(path), ckpt.META)):
            return _open_checkpoint(str(path))
        from deploy.remote import local_package

        path = local_package(str(path))
    d = Path(path)
    if (d / "model.json").is_file():
        pkg = read_package(d)
        if pkg.runtime not in formats.names():
            raise PackageError(
                f"{d / MANIFEST}: runtime {pkg.runtime!r} is not a known export format "
                f"({', '.join(formats.names())})"
            )
        runner = load_runner(pkg.runtime, pkg.model_file, pkg.state_shapes, threads)
        return OpenedModel(
            runner,
            pkg.input_size,
            pkg.reset_every,
            str(d),
            pkg.manifest["model_version"],
            pkg.manifest,
            pkg.camera,
        )
    if (d / ckpt.META).is_file():
        return _open_checkpoint(d)
    raise PackageError(
        f"{d}: neither a model package (no model.json) nor a checkpoint directory (no meta.json); "
        "give the --out of `deploy export` or a RUN_DIR/epoch_NNNN"
    )


def _open_checkpoint(d) -> OpenedModel:
    """A checkpoint directory or URI, run eagerly in PyTorch."""
    from deploy.evaluate.checkpoint import load_model
    from deploy.streaming import StepModule
    from trainer import checkpoint as ckpt

    model, cfg = load_model(d)
    step = StepModule(model).eval()
    meta = ckpt.read_meta(d)
    return OpenedModel(
        TorchRunner(step, step.state_shapes, "eager"),
        (cfg.model.image_width, cfg.model.image_height),
        cfg.data.clip_length - 1,
        str(d),
        model_version(d, meta),
        {"config": cfg},
        cfg.model.camera,
    )
