"""Export formats: the one table ``deploy export --format``, ``deploy infer`` and the packages read.

Each :class:`ExportFormat` says how the step network of a checkpoint
(:class:`deploy.streaming.StepModule`) becomes a package's network file and how that file
becomes a runner again:

    name      the ``--format`` value and the manifest's ``runtime``
    file      the network file's name inside the package (the manifest's sha256 covers it)
    writer    ``writer(job, path)``: write the network of ``job`` (:class:`ExportJob`) to ``path``
    runner    ``runner(path, state_shapes, threads)`` -> a :class:`deploy.runtime.Runner`
    software  extra ``software`` entries of the manifest (the ONNX opset, say)

Adding a format is one :func:`register` call; the CLI's ``--format`` choices,
``deploy.export.export_model`` (the writer, the file name, and the check of every export against
eager PyTorch through the format's own runner) and ``deploy.runtime`` (``load_runner``,
``open_model``) all look formats up here. A name not in the table is a
:class:`~deploy.package.PackageError` naming the known ones, never another format's writer.

The built-in entries name their functions as ``"module:attribute"``, imported on first use (as
the trainer names the eval service by entry point): ``deploy.export`` and ``deploy.runtime``
read this table, so it cannot import them, and ``deploy --help`` (which reads it for
``--format``'s choices) should not wait for torch or onnxruntime to load.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # (not deploy.runtime: it reads this table)
    import torch

    from deploy.streaming import StepModule
    from trainer.config import Config

ONNX_OPSET = 18
"""The ONNX opset the ONNX writer targets (recorded in the manifest's ``software``)."""


@dataclass(frozen=True)
class ExportJob:
    """What a writer gets: the step network of one checkpoint, in eval mode."""

    step: StepModule
    example: tuple[torch.Tensor, ...]
    """``(prev, cur, *state)``: uint8 ``[1, H, W, 3]`` frames and float32 state at the model's
    size; tracing exporters trace with it, and the export check compares on it."""
    config: Config
    """The checkpoint's training config (``config.model`` rebuilds the network)."""


Writer = Callable[[ExportJob, Path], None]
RunnerFactory = Callable[[Path, list[tuple[int, ...]], "int | None"], Any]
"""``(path, state_shapes, threads) -> deploy.runtime.Runner``."""


@dataclass(frozen=True)
class ExportFormat:
    """One entry of the table (see the module docstring)."""

    name: str
    file: str
    writer: Writer
    runner: RunnerFactory
    software: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""
    """A few words for ``deploy export --help``."""


_FORMATS: dict[str, ExportFormat] = {}


def register(fmt: ExportFormat, *, replace: bool = False) -> ExportFormat:
    """Add ``fmt`` to the table (``replace``: over an entry of the same name) and return it."""
    if not fmt.name or not fmt.name.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"format name {fmt.name!r}: letters, digits, '-' and '_' only")
    if not fmt.file or Path(fmt.file).name != fmt.file or fmt.file.endswith(".json"):
        # the manifest (model.json) and the network file share the package directory
        raise ValueError(f"format {fmt.name!r}: file {fmt.file!r} must be a plain, non-.json name")
    if fmt.name in _FORMATS and not replace:
        raise ValueError(f"format {fmt.name!r} is registered already")
    _FORMATS[fmt.name] = fmt
    return fmt


def unregister(name: str) -> None:
    """Remove format ``name`` (a test's or a plugin's); unknown names are ignored."""
    _FORMATS.pop(name, None)


def names() -> tuple[str, ...]:
    """The registered format names, in registration order (the built-ins first)."""
    return tuple(_FORMATS)


def get(name: str) -> ExportFormat:
    """The entry of ``name``, or :class:`~deploy.package.PackageError` naming the known ones."""
    try:
        return _FORMATS[name]
    except (KeyError, TypeError):
        # imported here: deploy.package loads torch (trainer.checkpoint), which `deploy --help`
        # and the CLI's --format choices need not wait for
        from deploy.package import PackageError

        raise PackageError(
            f"unknown export format {name!r}; known formats: {', '.join(names())}"
        ) from None


def _lazy(target: str) -> Callable:
    """``"module:attribute"`` as a callable that imports ``module`` when first called."""
    module, attr = target.split(":")

    def call(*args, **kwargs):
        return getattr(importlib.import_module(module), attr)(*args, **kwargs)

    call.__qualname__ = call.__name__ = target
    return call


register(
    ExportFormat(
        "torchscript",
        "model.ts",
        _lazy("deploy.export:write_torchscript"),
        _lazy("deploy.runtime:load_torchscript"),
        description="TorchScript (torch.jit.trace), run by torch.jit or libtorch",
    )
)
register(
    ExportFormat(
        "onnx",
        "model.onnx",
        _lazy("deploy.export:write_onnx"),
        _lazy("deploy.runtime:OnnxRunner"),
        software={"onnx_opset": ONNX_OPSET},
        description=f"ONNX opset {ONNX_OPSET} (torch.onnx dynamo exporter), run by ONNX Runtime",
    )
)
