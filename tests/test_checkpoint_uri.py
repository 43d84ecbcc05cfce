"""Checkpoints and run directories at ``pyarrow.fs`` URIs: ``file://`` (same code path as
``s3://``: staged locally, uploaded state.pt first and meta.json last), and a real S3 server
(moto's, on 127.0.0.1) for a checkpoint that is not local (state.pt downloaded to verify and
load). tests/test_cluster_s3.py runs the whole pipeline on ``s3://``."""

import json
import shutil
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

import pyarrow.fs as pafs
import pytest
import torch
from trainer_setup import tiny_config, tiny_store

from core.evaldb import EvalDB
from deploy.evaluate import cli as evaluate_cli
from deploy.evaluate.service import serve
from trainer import checkpoint as ckpt
from trainer.config import save_config
from trainer.loop import RayContext, _resume_state
from trainer.main import main


@pytest.fixture(autouse=True)
def private_tmp(tmp_path, monkeypatch):
    """The run's local working folder ($TMPDIR/poseconvgru-runs/...) inside the test's."""
    (tmp_path / "tmpdir").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmpdir"))


def _state(epoch: int) -> dict:
    return {"epoch": epoch, "step": 10 * epoch, "model": {"w": torch.full((3,), float(epoch))}}


def _lines(path: Path, kind: str) -> list[dict]:
    return [r for r in map(json.loads, path.read_text().splitlines()) if r["kind"] == kind]


def test_save_load_list_through_a_file_uri_and_a_truncated_one_is_refused(tmp_path):
    run = (tmp_path / "bucket" / "run").as_uri()
    for epoch in (0, 1):
        assert ckpt.save(ckpt.join(run, ckpt.dir_name(epoch)), _state(epoch), {"loss": 1.0})
    listed = ckpt.listed(run)
    assert listed == [f"{run}/epoch_0001", f"{run}/epoch_0000"]  # URIs, newest first
    assert ckpt.read_meta(listed[0])["epoch"] == 1
    assert torch.equal(ckpt.load(listed[0])["model"]["w"], torch.ones(3))
    # Cut short: the newest state.pt loses its second half; the message names the URI.
    state = tmp_path / "bucket" / "run" / "epoch_0001" / "state.pt"
    state.write_bytes(state.read_bytes()[: state.stat().st_size // 2])
    with pytest.raises(ckpt.CheckpointError, match="truncated") as e:
        ckpt.load(listed[0])
    assert str(e.value).startswith(f"{run}/epoch_0001/state.pt:")
    # An upload that stopped before meta.json: incomplete, never taken for whole.
    (tmp_path / "bucket" / "run" / "epoch_0002").mkdir()
    shutil.copy(state, tmp_path / "bucket" / "run" / "epoch_0002" / "state.pt")
    said = []
    where, got = ckpt.newest_valid(run, log=said.append)
    assert where == f"{run}/epoch_0000" and got["epoch"] == 0
    assert [s.split(": ")[1] for s in said] == [
        "skipping checkpoint epoch_0002",
        "skipping checkpoint epoch_0001",
    ]
    assert "no meta.json" in said[0]
    # Saved again over the broken one: whole again.
    ckpt.save(listed[0], _state(1))
    assert ckpt.newest_valid(run, log=said.append)[0] == f"{run}/epoch_0001"
    assert ckpt.listed((tmp_path / "none").as_uri()) == []


def test_a_checkpoint_off_the_local_disk_is_downloaded_verified_and_loaded(s3):
    """On a real S3 server (moto's on 127.0.0.1), as Ray hands it back: a (filesystem, path)
    pair."""
    fs, path = pafs.FileSystem.from_uri(s3.uri("run"))
    run = (fs, path)
    ckpt.save(ckpt.join(run, "epoch_0003"), _state(3))
    (found,) = ckpt.listed(run)
    assert found == (fs, f"{path}/epoch_0003") and ckpt.load(found)["step"] == 30
    # A worker restarted by Ray gets the checkpoint back as (filesystem, path).
    ctx = object.__new__(RayContext)
    c = SimpleNamespace(filesystem=fs, path=f"{path}/epoch_0003")
    ctx.train = SimpleNamespace(get_checkpoint=lambda: c)
    where, state = _resume_state(ctx, "unused://", log=print)
    assert ckpt.describe(where) == f"s3://{path}/epoch_0003" and state["epoch"] == 3
    # Same size, other bytes: the sha256 of the download refuses it.
    with fs.open_input_stream(f"{path}/epoch_0003/state.pt") as f:
        data = bytearray(f.read())
    data[-30] ^= 0xFF
    with fs.open_output_stream(f"{path}/epoch_0003/state.pt") as f:
        f.write(bytes(data))
    with pytest.raises(ckpt.CheckpointError, match=f"s3://{path}/epoch_0003/state.pt: sha256"):
        ckpt.load(found)


@pytest.fixture(scope="module")
def uri_run(tmp_path_factory):
    """A --local run with store and run directory given as file:// URIs: 1 epoch, then the
    working folder is lost (another machine) and a rerun asks for 3. Shared: trained once."""
    root = tmp_path_factory.mktemp("uri_run")
    (root / "tmpdir").mkdir()
    store = tiny_store(root / "store").as_uri()
    run = (root / "bucket" / "runs" / "gru").as_uri()
    cfg = tiny_config(store, run, "epochs=1")
    save_config(cfg, root / "run.toml")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tempfile, "tempdir", str(root / "tmpdir"))
        assert main(["--config", str(root / "run.toml"), "--local", "-q"]) == 0
        work = ckpt.work_dir(run)
        assert work.is_relative_to(root / "tmpdir") and (work / "metrics.jsonl").is_file()
        shutil.rmtree(work)
        assert main(["--config", str(root / "run.toml"), "--local", "-q", "--epochs", "3"]) == 0
    return store, run, root / "bucket" / "runs" / "gru"


def test_a_local_run_writes_and_resumes_at_a_uri(uri_run):
    store, run, where = uri_run
    assert [ckpt.name(d) for d in ckpt.listed(run)] == ["epoch_0002", "epoch_0001", "epoch_0000"]
    assert not list(where.glob("epoch_*/*.tmp")) and (where / "config.toml").is_file()
    # Continued after epoch 0 (not restarted), its history carried over from the run directory.
    assert [s["start_epoch"] for s in _lines(where / "metrics.jsonl", "start")] == [0, 1]
    assert [e["epoch"] for e in _lines(where / "metrics.jsonl", "epoch")] == [0, 1, 2]
    assert list((where / "tensorboard").glob("events.out.tfevents.*"))
    state = ckpt.load(f"{run}/epoch_0002")
    assert state["epoch"] == 2 and state["config"]["run_dir"] == run


def test_evaluate_checkpoint_and_serve_on_a_uri_run(uri_run, tmp_path, capsys):
    store, run, where = uri_run
    argv = ["checkpoint", f"{run}/epoch_0002", "--store", store, "--sequences", "v"]
    assert evaluate_cli.main([*argv, "--out", str(tmp_path / "out"), "--json"]) == 0
    (row,) = map(json.loads, capsys.readouterr().out.splitlines())
    assert row["sequence"] == "v" and row["frames"] == 17 and (tmp_path / "out" / "v.txt").is_file()
    # A checkpoint whose meta.json landed before its state.pt is left for the next pass.
    (where / "epoch_0003").mkdir()
    shutil.copy(where / "epoch_0002" / "meta.json", where / "epoch_0003")
    db = tmp_path / "eval.sqlite"
    r = serve(run, db, sequences=["v"], once=True, log=lambda s: None)
    assert r.scored == [0, 1, 2] and not r.failed
    ck = EvalDB(db).checkpoints("gru")
    assert [c["path"] for c in ck] == [f"{run}/epoch_000{i}" for i in range(3)]
    assert (where / "eval" / "epoch_0002" / "v.txt").is_file()  # uploaded beside the run
    (metrics,) = EvalDB(db).con.execute("SELECT metrics FROM scores WHERE epoch = 0").fetchone()
    assert json.loads(metrics)["trajectory"] == f"{run}/eval/epoch_0000/v.txt"
    # the report of a URI run: its metrics.jsonl and best trajectories are fetched
    out = tmp_path / "report"
    assert evaluate_cli.main(["report", run, "--db", str(db), "--out", str(out)]) == 0
    page = (out / "report.html").read_text()
    assert (
        "gru" in page
        and (out / "loss.png").is_file()
        and (out / "trajectory_validation_v.png").is_file()
    )


@pytest.mark.slow
def test_ray_fit_with_a_file_uri_run_dir(tmp_path):
    import ray
    import ray.cloudpickle

    from trainer.launch import fit

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    store = tiny_store(tmp_path / "store")
    run = (tmp_path / "bucket" / "ddp").as_uri()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        result = fit(tiny_config(store, run, "scaling.num_workers=2"), progress=False, log=lambda s: None)  # fmt: skip
    finally:
        ray.shutdown()
    assert result.error is None
    where = tmp_path / "bucket" / "ddp"
    assert [ckpt.name(d) for d in ckpt.listed(run)] == ["epoch_0001", "epoch_0000"]
    state = ckpt.load(f"{run}/epoch_0001")
    assert state["config"]["run_dir"] == run and len(state["rng"]) == 2
    assert [e["epoch"] for e in _lines(where / "metrics.jsonl", "epoch")] == [0, 1]
    assert (where / "config.toml").is_file()
