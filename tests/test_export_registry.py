"""Export formats come from one table (``deploy.formats``): a format registered here, in this
file only, is what ``deploy export --format`` writes and ``deploy infer`` runs; a name not in
the table is an error naming the known ones, never the ONNX writer."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from factories import make_kitti
from test_deploy import H, W, tiny_checkpoint

from core.model import ModelConfig, build_model
from core.trajectory_io import read_kitti_poses
from deploy import formats
from deploy.cli import main
from deploy.export import export_model
from deploy.package import PackageError, read_package
from deploy.runtime import TorchRunner, load_runner, open_model
from deploy.streaming import StepModule

CONFIG_KEY = "__model_config__"


def write_npz(job: formats.ExportJob, path) -> None:
    """The step's weights as numpy arrays, and the model config that rebuilds the network."""
    arrays = {k: v.numpy() for k, v in job.step.state_dict().items()}
    np.savez(path, **{CONFIG_KEY: np.array(json.dumps(job.config.model.to_dict()))}, **arrays)


def run_npz(path, state_shapes, threads=None) -> TorchRunner:
    """The network rebuilt from the .npz and run eagerly in PyTorch."""
    with np.load(path) as z:
        cfg = ModelConfig.from_dict(json.loads(str(z[CONFIG_KEY])))
        weights = {k: torch.from_numpy(z[k]) for k in z.files if k != CONFIG_KEY}
    step = StepModule(build_model(cfg)).eval()
    step.load_state_dict(weights)
    return TorchRunner(step, state_shapes, "toy")


@pytest.fixture
def toy():
    """The toy format, registered for one test (the table is the process's)."""
    fmt = formats.register(
        formats.ExportFormat(
            "toy", "model.npz", write_npz, run_npz, software={"numpy": np.__version__}
        )
    )
    yield fmt
    formats.unregister("toy")


def test_a_registered_format_exports_and_infers_through_the_cli(tmp_path, toy, capsys):
    ck = tiny_checkpoint(tmp_path)
    pkg = tmp_path / "pkg"
    assert main(["export", str(ck), "--format", "toy", "--out", str(pkg)]) == 0
    assert "wrote" in capsys.readouterr().out
    manifest = read_package(pkg).manifest  # its checksum verified
    assert (manifest["runtime"], manifest["file"]) == ("toy", "model.npz")
    assert (
        manifest["software"]["numpy"] == np.__version__ and "onnx_opset" not in manifest["software"]
    )
    assert sorted(p.name for p in pkg.iterdir()) == ["model.json", "model.npz"]

    seq = make_kitti(tmp_path / "kitti", {"00": 6}, width=W, height=H) / "sequences" / "00"
    for model, name in ((pkg, "toy"), (ck, "eager")):
        assert main(["infer", str(model), str(seq), "--out", str(tmp_path / name), "-q"]) == 0
    summary = json.loads((tmp_path / "toy" / "summary.json").read_text())
    assert summary["runtime"] == "toy" and summary["estimated"] == 6
    # the same weights in the same eager network: the checkpoint's trajectory, to the bit
    np.testing.assert_array_equal(
        read_kitti_poses(tmp_path / "toy" / "00.txt"),
        read_kitti_poses(tmp_path / "eager" / "00.txt"),
    )


def test_the_cli_choices_are_the_table(toy, capsys):
    with pytest.raises(SystemExit):
        main(["export", "--help"])
    help_text = capsys.readouterr().out
    assert "{torchscript,onnx,toy}" in help_text


def test_an_unknown_format_is_an_error_naming_the_known_ones(tmp_path, capsys):
    ck = tiny_checkpoint(tmp_path)
    out = tmp_path / "pkg"
    with pytest.raises(SystemExit) as exc:
        main(["export", str(ck), "--format", "tflite", "--out", str(out)])
    assert exc.value.code == 2  # a usage error
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "invalid choice: 'tflite'" in err and "torchscript" in err and "onnx" in err
    assert not out.exists()
    # the library refuses it too, before reading the checkpoint; so does the runner lookup
    known = "unknown export format 'tflite'; known formats: torchscript, onnx"
    with pytest.raises(PackageError, match=f"^{known}$"):
        export_model(ck, "tflite", out)
    with pytest.raises(PackageError, match=known):
        load_runner("tflite", tmp_path / "model.tflite", [])
    assert not out.exists()


def test_a_package_of_an_unregistered_format_is_refused(tmp_path, toy):
    pkg = export_model(tiny_checkpoint(tmp_path), "toy", tmp_path / "pkg")
    formats.unregister("toy")
    with pytest.raises(PackageError, match=r"model.json: runtime 'toy' is not a known export format \(torchscript, onnx\)"):  # fmt: skip
        open_model(pkg)


def test_register_refuses_a_clash_or_a_bad_entry(toy):
    with pytest.raises(ValueError, match="'toy' is registered already"):
        formats.register(toy)
    assert formats.register(toy, replace=True) is toy
    for name, file, what in (
        ("to y", "model.x", "letters, digits, '-' and '_' only"),
        ("x", "sub/model.x", "must be a plain, non-.json name"),
        ("x", "model.json", "must be a plain, non-.json name"),
    ):
        with pytest.raises(ValueError, match=what):
            formats.register(formats.ExportFormat(name, file, write_npz, run_npz))
    assert formats.names() == ("torchscript", "onnx", "toy")
