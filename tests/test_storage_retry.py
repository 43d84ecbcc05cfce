"""Object storage that blinks: the retrying filesystem (core/store/retry.py) against a real S3
server (moto's) behind a loopback proxy that a test cuts and restores (tests/s3_proxy.py)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from factories import make_kitti, make_store
from s3_proxy import CuttableProxy

from core.errors import StoreError
from core.store import ClipStore
from core.store.location import Location
from core.store.retry import (
    RETRY_ENV,
    StorageAccessError,
    StorageUnavailable,
    call,
    retry_budget_s,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def proxy(s3, monkeypatch):
    """The test bucket reached through a cuttable proxy (the environment points at it)."""
    with CuttableProxy(s3.endpoint) as p:
        monkeypatch.setenv("AWS_ENDPOINT_URL", p.endpoint)
        yield p


def test_an_upload_and_a_read_ride_out_a_short_outage(s3, proxy):
    loc = Location(s3.uri("x"))
    loc.put_bytes("a.bin", b"abc" * 1000)
    proxy.cut_for(3)
    t0 = time.monotonic()
    loc.put_bytes("b.bin", b"during the outage")
    assert time.monotonic() - t0 >= 2.5  # it waited for the endpoint, then went through
    assert s3.client.get_object(Bucket=s3.bucket, Key="x/b.bin")["Body"].read() == (
        b"during the outage"
    )
    proxy.cut_for(3)
    assert loc.read_bytes("a.bin") == b"abc" * 1000
    assert loc.list("") == {"a.bin": 3000, "b.bin": 17}


def test_a_store_reads_through_an_outage(s3, proxy, tmp_path):
    import numpy as np
    import pyarrow.fs as pafs

    from core.store.location import filesystem_from_uri

    local = make_store(tmp_path / "store", {"a": 12}, width=32, height=16)
    fs, path = filesystem_from_uri(s3.uri("store"))
    pafs.copy_files(str(local), path, destination_filesystem=fs)
    proxy.cut_for(3)
    store = ClipStore.open(s3.uri("store"), verify=True)  # every shard's sha256, mid-outage
    proxy.cut_for(3)
    ref = ClipStore.open(local)
    assert np.array_equal(store.images("a", range(12)), ref.images("a", range(12)))
    assert np.array_equal(store.poses("a"), ref.poses("a"))


def test_an_outage_past_the_budget_is_one_line_naming_the_uri(s3, proxy, monkeypatch):
    loc = Location(s3.uri("x"))
    loc.put_bytes("a.bin", b"abc")
    monkeypatch.setenv(RETRY_ENV, "2")
    proxy.cut()
    t0 = time.monotonic()
    with pytest.raises(StorageUnavailable) as e:
        loc.read_bytes("a.bin")
    assert time.monotonic() - t0 < 30
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(f"{s3.uri('x')}/a.bin: object storage unreachable for 2 s")
    assert "NETWORK_CONNECTION" in msg and "rerun the same command" in msg


def test_a_missing_bucket_is_one_line_at_once(s3, tmp_path):
    make_kitti(tmp_path / "src", {"00": 8}, width=32, height=16)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "ingest.cli", "kitti", str(tmp_path / "src"),
         "--out", "s3://no-such-bucket/store", "-q"],
        capture_output=True, text=True, cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=120,
    )  # fmt: skip
    assert time.monotonic() - t0 < 30  # not retried for a minute
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "s3://no-such-bucket/store: bucket 'no-such-bucket' does not exist" in lines[0]
    assert "aws s3 mb s3://no-such-bucket" in lines[0]
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_faults_are_sorted_into_retried_refused_and_passed_on(monkeypatch):
    monkeypatch.setenv(RETRY_ENV, "0")  # no waiting: only the classification is under test
    tries = []

    def failing(message, exc=OSError):
        def f():
            tries.append(message)
            raise exc(message)

        return f

    refused = "AWS Error NETWORK_CONNECTION during HeadObject operation: curlCode: 7, Could not"
    with pytest.raises(StorageUnavailable, match="unreachable for 0 s"):
        call("s3://b/k", failing(refused))
    for slow in ["AWS Error SLOW_DOWN during PutObject operation", "HTTP response code: 503"]:
        with pytest.raises(StorageUnavailable):
            call("s3://b/k", failing(slow))
    denied = "AWS Error ACCESS_DENIED during HeadObject operation: Access Denied"
    with pytest.raises(StorageAccessError, match="access refused.*check the credentials"):
        call("s3://b/k", failing(denied))
    with pytest.raises(StorageAccessError, match="bucket 'b' does not exist"):
        call("s3://b/k", failing("AWS Error NO_SUCH_BUCKET during CreateMultipartUpload"))
    with pytest.raises(FileNotFoundError):  # a missing object is an answer, not a fault
        call("s3://b/k", failing("Path does not exist 'b/k'", FileNotFoundError))
    with pytest.raises(OSError, match="object storage cannot append"):  # passed on as it is
        call("s3://b/k", failing("object storage cannot append"))
    assert len(tries) == 7  # each tried once: the budget is 0


def test_the_retry_budget_is_read_from_the_environment(monkeypatch):
    monkeypatch.delenv(RETRY_ENV, raising=False)
    assert retry_budget_s() == 60
    monkeypatch.setenv(RETRY_ENV, "150")
    assert retry_budget_s() == 150
    for bad in ["-1", "soon", "nan"]:
        monkeypatch.setenv(RETRY_ENV, bad)
        with pytest.raises(StoreError, match=f"{RETRY_ENV}=.*expected seconds >= 0"):
            retry_budget_s()


def test_a_retried_call_waits_with_a_growing_bounded_back_off(monkeypatch):
    import core.store.retry as retry

    monkeypatch.setenv(RETRY_ENV, "60")
    clock = [0.0]
    sleeps = []
    monkeypatch.setattr(retry.time, "monotonic", lambda: clock[0])

    def sleep(s):
        sleeps.append(s)
        clock[0] += s

    monkeypatch.setattr(retry.time, "sleep", sleep)
    n = [0]

    def flaky():
        n[0] += 1
        if n[0] < 12:
            raise OSError("AWS Error NETWORK_CONNECTION: curlCode: 7")
        return "answer"

    assert call("s3://b/k", flaky) == "answer"
    assert sleeps[:5] == [0.5, 1.0, 2.0, 4.0, 8.0] and max(sleeps) == 8.0
    assert sum(sleeps) <= 60
