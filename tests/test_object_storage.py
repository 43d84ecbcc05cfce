"""Ingest to object storage, against a real S3 server on 127.0.0.1 (moto's): the same
guarantees as a local store (shards first, indexes, manifest last; kill -9 then rerun gives the
same content), with the endpoint and credentials passed as users pass them."""

import os
import signal
import subprocess
import sys
import time

import pytest
from factories import make_kitti

from core.errors import StoreError
from core.store import ClipStore
from ingest.cli import main
from ingest.from_kitti import ingest_kitti


def _digests(uri):
    store = ClipStore.open(uri, verify=True)
    return [(s.path, s.sha256) for s in store.manifest.shards], {
        k: v.sha256 for k, v in store.manifest.indexes.items()
    }


def _keys(s3, prefix):
    pages = s3.client.get_paginator("list_objects_v2").paginate(Bucket=s3.bucket, Prefix=prefix)
    return [o["Key"] for page in pages for o in page.get("Contents", [])]


def test_ingest_kitti_to_s3_writes_what_a_local_ingest_writes(s3, tmp_path, capsys):
    src = make_kitti(tmp_path / "kitti", {"00": 23, "01": 5})
    ingest_kitti(src, tmp_path / "local", progress=False, frames_per_shard=4)
    assert main(["kitti", str(src), "--out", s3.uri("store"), "--frames-per-shard", "4",
                 "--workers", "2", "-q"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert f"to {s3.uri('store')}" in out
    assert _digests(s3.uri("store")) == _digests(tmp_path / "local")
    keys = _keys(s3, "store/")
    assert not [k for k in keys if k.endswith(".tmp") or "/.ingest/" in k]
    assert not (tmp_path / "s3:").exists()
    # a rerun: nothing to do; another sequence: added beside
    assert main(["kitti", str(src), "--out", s3.uri("store"), "--frames-per-shard", "4",
                 "-q"]) == 0  # fmt: skip
    assert "already ingested, nothing to do: 00, 01" in capsys.readouterr().out


@pytest.mark.slow
def test_kill_9_then_rerun_to_s3_gives_the_same_store(s3, tmp_path):
    src = make_kitti(tmp_path / "kitti", {"00": 120}, width=64, height=48)
    ingest_kitti(src, tmp_path / "whole", progress=False, frames_per_shard=1)
    cmd = [sys.executable, "-m", "ingest.cli", "kitti", str(src), "--out", s3.uri("s"),
           "--frames-per-shard", "1", "--workers", "2", "-q"]  # fmt: skip
    env = {**os.environ, **s3.env}
    proc = subprocess.Popen(cmd, start_new_session=True, env=env)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(_keys(s3, "s/shards/00/")) < 5:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)  # the whole process group: workers die too
    proc.wait()
    done_before = len(_keys(s3, "s/shards/00/"))
    assert 5 <= done_before < 120, "the kill came too late to test anything"
    assert "s/manifest.json" not in _keys(s3, "s/")
    with pytest.raises(StoreError, match="no manifest.json: the store is incomplete"):
        ClipStore.open(s3.uri("s"))
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=env)
    assert rerun.returncode == 0, rerun.stderr
    assert "reused from an interrupted run" in rerun.stdout
    assert _digests(s3.uri("s")) == _digests(tmp_path / "whole")
    assert not [k for k in _keys(s3, "s/") if "/.ingest/" in k]


def test_deploy_export_and_infer_from_and_to_s3(s3, tmp_path, capsys):
    """A checkpoint on S3 exported to S3; the package run from S3 on a store on S3, its
    trajectory uploaded: what the end-to-end cluster test does, without Ray."""
    from factories import make_store
    from test_deploy import H, W, tiny_checkpoint

    from deploy.cli import main as deploy
    from trainer import checkpoint as ckpt

    local = tiny_checkpoint(tmp_path)
    remote = s3.uri("runs/run/epoch_0003")
    ckpt.upload(local, remote)
    make_store(s3.uri("store"), {"a": 12}, width=W, height=H)
    assert deploy(["export", remote, "--format", "onnx", "--out", s3.uri("models/m")]) == 0
    assert f"wrote {s3.uri('models/m')}/" in capsys.readouterr().out
    keys = _keys(s3, "models/m/")
    assert keys[-1:] != [] and {k.rsplit("/", 1)[1] for k in keys} == {"model.onnx", "model.json"}
    # a second export to the same place is refused unless --overwrite, as locally
    assert deploy(["export", remote, "--format", "onnx", "--out", s3.uri("models/m")]) == 1
    assert "exists; pass --overwrite" in capsys.readouterr().err
    args = ["infer", s3.uri("models/m"), s3.uri("store"), "--sequence", "a", "--out", s3.uri("vo")]
    assert deploy([*args, "-q"]) == 0
    out = capsys.readouterr().out
    assert f"{s3.uri('vo')}/a.txt" in out
    text = s3.client.get_object(Bucket=s3.bucket, Key="vo/a.txt")["Body"].read().decode()
    assert len(text.splitlines()) == 12
    # the checkpoint itself runs from S3 too (eagerly), named as its package is
    assert deploy(["infer", remote, s3.uri("store"), "--sequence", "a", "--out",
                   str(tmp_path / "vo"), "-q"]) == 0  # fmt: skip
    assert (tmp_path / "vo" / "a.txt").is_file()
