"""``deploy export``: a training checkpoint -> a self-contained model package (TorchScript or ONNX).

The format (its writer, file name and runner) is an entry of ``deploy.formats``; the writers of
the built-in ones are here. Both hold :class:`deploy.streaming.StepModule`: one frame pair per
call, the ConvGRU state as explicit inputs and outputs (ONNX names ``prev``, ``cur``, ``h0``..
-> ``pose``, ``h0_out``..), uint8 frames in, normalisation inside. Shapes are static (batch 1,
the training size): a package serves one camera stream at the size it was trained for. After
writing, the exported network (any format's, through its runner) is run once against eager
PyTorch on a random pair and refused when the two differ by more than ``tolerance`` (the tests
check 1e-4 on random and synthetic-world frames).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import io
import warnings
from pathlib import Path

import numpy as np
import torch

from core.out_path import check_out
from deploy import formats
from deploy.formats import ONNX_OPSET, ExportJob
from deploy.package import (
    MANIFEST,
    PackageError,
    model_version,
    software_version,
    write_package,
)
from deploy.streaming import StepModule
from trainer import checkpoint as ckpt
from trainer.config import config_to_dict

TOLERANCE = 1e-4


def _names(n_state: int) -> tuple[list[str], list[str]]:
    ins = ["prev", "cur", *(f"h{i}" for i in range(n_state))]
    outs = ["pose", *(f"h{i}_out" for i in range(n_state))]
    return ins, outs


def _example(step: StepModule, height: int, width: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (2, 1, height, width, 3), dtype=torch.uint8, generator=g)
    state = [torch.randn(s, generator=g) * 0.1 for s in step.state_shapes]
    return (frames[0], frames[1], *state)


def write_torchscript(job: ExportJob, path: Path) -> None:
    """The ``torchscript`` format's writer: the step traced on ``job.example``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TorchScript's deprecation notice; the format still loads
        traced = torch.jit.trace(job.step, job.example, check_trace=False)
        torch.jit.save(traced, str(path))


def write_onnx(job: ExportJob, path: Path) -> None:
    """The ``onnx`` format's writer: the step as ONNX through the exporter torch recommends
    (``dynamo=True``: torch.export, then onnxscript); one file (``external_data=False``: the
    paper's network is ~0.8 GB, under protobuf's 2 GB). ``export_model`` checks it against
    eager PyTorch like every package."""
    import logging

    step, example = job.step, job.example
    ins, outs = _names(len(example) - 2)
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # "torchvision is not installed" notes from the registry
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            torch.onnx.export(
                step,
                example,
                str(path),
                input_names=ins,
                output_names=outs,
                opset_version=ONNX_OPSET,
                dynamo=True,
                external_data=False,
                verbose=False,
            )
    finally:
        quiet.setLevel(level)


def export_model(
    checkpoint: str | Path, runtime: str, out: str | Path, overwrite: bool = False
) -> Path:
    """Write the package of ``checkpoint`` (an ``epoch_NNNN`` directory) in export format
    ``runtime`` (a name in ``deploy.formats``) to ``out``."""
    fmt = formats.get(runtime)  # an unknown name fails here, before the checkpoint is read
    check_package_out(checkpoint, out, overwrite)
    from deploy.evaluate.checkpoint import load_model

    model, cfg = load_model(checkpoint)
    meta = ckpt.read_meta(checkpoint)
    step = StepModule(model).eval()
    job = ExportJob(step, _example(step, cfg.model.image_height, cfg.model.image_width), cfg)

    def write(path: Path) -> None:
        with torch.no_grad():
            fmt.writer(job, path)
        check_export(step, runtime, path, job.example)

    manifest = _manifest(checkpoint, meta, cfg, step, fmt)
    return write_package(out, runtime, fmt.file, write, manifest, overwrite)


def check_package_out(checkpoint: str | Path, out: str | Path, overwrite: bool) -> None:
    """Refuse, before the checkpoint is read, an ``out`` the package cannot replace safely: a
    file, ``.`` or ``..``, the checkpoint or a folder holding it or inside it (``--overwrite``
    deletes ``out`` first), or, with ``overwrite``, an existing folder that is no package and
    not empty (a run directory, a home folder)."""
    check_out(out, "--out", [checkpoint], replaces=True)
    path = Path(out)
    if path.name in ("", ".", ".."):
        raise PackageError(f"--out {out}: name the package's own folder, e.g. models/gru-onnx")
    if overwrite and path.is_dir() and any(path.iterdir()) and not (path / MANIFEST).is_file():
        raise PackageError(
            f"--out {out}: not a model package (no {MANIFEST}), and --overwrite would delete "
            "it; choose another --out"
        )


def _manifest(checkpoint, meta: dict, cfg, step: StepModule, fmt: formats.ExportFormat) -> dict:
    """The package manifest less what ``write_package`` adds (kind, format, runtime, file,
    sha256, bytes): see ``deploy.package``."""
    h, w = cfg.model.image_height, cfg.model.image_width
    ins, outs = _names(len(step.state_shapes))
    return {
        "model_version": model_version(checkpoint, meta),
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "software": {
            "poseconvgru": software_version(),
            "torch": torch.__version__,
            **fmt.software,
        },
        "variant": cfg.model.variant,
        "input": {
            "names": ins[:2],
            "width": w,
            "height": h,
            "shape": [1, h, w, 3],
            "dtype": "uint8",
            "layout": "NHWC",
            "color": "RGB",
            "camera": {
                "model": "pinhole, no distortion; pixel centres at integer coordinates",
                "fx": cfg.model.fx,
                "fy": cfg.model.fy,
                "cx": cfg.model.cx,
                "cy": cfg.model.cy,
            },
            "resize": "resampled from the source's calibration into `camera` "
            "(core.camera.resample: INTER_AREA shrink, bilinear, black outside the source)",
            "normalisation": "x / 255 - 0.5, inside the network",
        },
        "state": [
            {"name": n, "output": o, "shape": list(s), "dtype": "float32", "initial": "zeros"}
            for n, o, s in zip(ins[2:], outs[1:], step.state_shapes, strict=True)
        ],
        "output": {
            "name": "pose",
            "shape": [1, 6],
            "dtype": "float32",
            "meaning": "dx dy dz (metres), rx ry rz (Euler angles, radians; core.geometry) of "
            "frame `cur` in the camera frame of `prev` (KITTI camera axes: x right, y down, z forward)",
        },
        "reset_every": cfg.data.clip_length - 1,
        "checkpoint": {
            "path": str(Path(checkpoint).resolve()),
            "epoch": meta["epoch"],
            "sha256": meta["sha256"],
            "metrics": meta.get("metrics", {}),
        },
        "config": config_to_dict(cfg),
    }


def check_export(
    step: StepModule, runtime: str, path: Path, example, tol: float = TOLERANCE
) -> float:
    """Largest difference between the exported network at ``path`` and eager ``step`` on
    ``example``; :class:`PackageError` when it exceeds ``tol`` (absolute for outputs up to 1,
    relative above: float32 sums in another order differ in proportion to their size)."""
    from deploy.runtime import load_runner

    with torch.no_grad():
        ref = [t.numpy() for t in step(*example)]
    runner = load_runner(runtime, path, step.state_shapes)
    got = runner.raw(*[t.numpy() for t in example])
    worst = max(
        float(np.abs(a - b).max() / max(1.0, float(np.abs(a).max())))
        for a, b in zip(ref, got, strict=True)
    )
    if not worst <= tol:
        raise PackageError(
            f"{path}: the exported {runtime} network differs from PyTorch by {worst:.3g} (> {tol}); "
            "not written"
        )
    return worst
