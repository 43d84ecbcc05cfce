"""Exported model packages: ``deploy export`` writes one, ``deploy infer`` and the runtimes read it.

A package is a directory::

    model.ts | model.onnx   the step network (deploy.streaming.StepModule), TorchScript or ONNX
                            (each export format's file name: ``deploy.formats``)
    model.json              the manifest, written last: what a runtime needs to feed the network

The manifest (``PACKAGE_FORMAT`` 1) holds the runtime (the export format's name) and file name,
the file's sha256 and size, the input contract (two uint8 RGB frames ``[1, H, W, 3]`` at the
model's size, each resampled from its source's calibration into the model's canonical pinhole
camera ``input.camera``: fx, fy, cx, cy in pixels at that size, ``core.camera.resample``; the
network normalises ``x / 255 - 0.5`` itself), the state tensors (name, shape, dtype; zeros start
a sequence), the output (``pose`` ``[1, 6]``: dx, dy, dz metres and
Euler rx, ry, rz radians of the current camera in the previous one's frame), ``reset_every`` (the
pairs per training clip: the default state-reset period of streaming), the training config, the
source checkpoint (path, epoch, sha256, metrics), the model version and the software versions.

A package is written into a temporary sibling directory and renamed into place, so a directory
named like the package is whole; :func:`read_package` checks the checksum before anything runs
(and ``deploy.runtime.open_model`` that its runtime is a registered format).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from core.camera import Pinhole
from core.errors import PoseConvGRUError
from trainer.checkpoint import sha256_of, verify_file  # one check for checkpoints, packages

PACKAGE_FORMAT = 1
MANIFEST = "model.json"
KIND = "poseconvgru-model"


class PackageError(PoseConvGRUError):
    """A model package is missing, incomplete, corrupt or not one of ours."""


@dataclass
class ModelPackage:
    """A verified package: its directory and manifest."""

    path: Path
    manifest: dict

    @property
    def runtime(self) -> str:
        return self.manifest["runtime"]

    @property
    def model_file(self) -> Path:
        return self.path / self.manifest["file"]

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) in pixels the frames must be resized to."""
        i = self.manifest["input"]
        return int(i["width"]), int(i["height"])

    @property
    def camera(self) -> Pinhole:
        """The model's canonical camera, which frames are resampled into. A package written
        before the camera was recorded gets the default a config without one gets (KITTI's
        camera at the input size, principal point centred)."""
        c = self.manifest["input"].get("camera")
        w, h = self.input_size
        if c is None:
            return Pinhole.kitti(w, h)
        return Pinhole(c["fx"], c["fy"], c["cx"], c["cy"], w, h)

    @property
    def state_shapes(self) -> list[tuple[int, ...]]:
        return [tuple(s["shape"]) for s in self.manifest["state"]]

    @property
    def reset_every(self) -> int:
        return int(self.manifest["reset_every"])


def model_version(checkpoint: str | Path, meta: dict) -> str:
    """``RUN-epochNNNN-<first 8 hex of the checkpoint's sha256>``: names a model the same way
    whether it runs from its package or straight from the checkpoint (a URI's run too)."""
    from trainer import checkpoint as ckpt

    c = str(checkpoint)
    run = ckpt.name(ckpt.parent(c)) if ckpt.is_uri(c) else Path(c).resolve().parent.name
    return f"{run}-epoch{meta['epoch']:04d}-{meta['sha256'][:8]}"


def software_version() -> str:
    """The installed poseconvgru distribution's version ("unknown" when run from a bare tree)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("poseconvgru")
    except PackageNotFoundError:
        return "unknown"


def read_package(path: str | Path) -> ModelPackage:
    """The package at ``path`` after checking its manifest and checksum, or :class:`PackageError`."""
    d = Path(path)
    try:
        manifest = json.loads((d / MANIFEST).read_text())
    except FileNotFoundError:
        raise PackageError(
            f"{d}: no {MANIFEST}; not a model package (make one with `deploy export CKPT --format "
            f"onnx --out {d}`), or an export that did not finish"
        ) from None
    except (OSError, ValueError) as exc:
        raise PackageError(f"{d / MANIFEST}: unreadable ({exc})") from None
    if manifest.get("kind") != KIND or manifest.get("format") != PACKAGE_FORMAT:
        raise PackageError(
            f"{d / MANIFEST}: kind {manifest.get('kind')!r} format {manifest.get('format')!r}, "
            f"expected {KIND!r} format {PACKAGE_FORMAT}"
        )
    if not isinstance(manifest.get("runtime"), str) or not isinstance(manifest.get("file"), str):
        raise PackageError(f"{d / MANIFEST}: no runtime or file named")
    file = d / manifest["file"]
    if not file.is_file():
        raise PackageError(f"{d}: {manifest['file']} is missing")
    verify_file(file, manifest, MANIFEST, PackageError)
    return ModelPackage(d, manifest)


def write_package(
    out: str | Path, runtime: str, file: str, write_model, manifest: dict, overwrite: bool
) -> Path:
    """Create package ``out`` of export format ``runtime`` (``deploy.formats``):
    ``write_model(path)`` writes the network file ``file``, then the manifest (``manifest`` plus
    file, checksum and format fields) goes in and the directory is renamed into place. An
    existing ``out`` is refused unless ``overwrite``."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise PackageError(f"{out} exists; pass --overwrite to replace it, or choose another --out")
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        write_model(tmp / file)
        digest, size = sha256_of(tmp / file)
        full = {
            "kind": KIND,
            "format": PACKAGE_FORMAT,
            "runtime": runtime,
            "file": file,
            "sha256": digest,
            "bytes": size,
            **manifest,
        }
        (tmp / MANIFEST).write_text(json.dumps(full, indent=1) + "\n")
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
