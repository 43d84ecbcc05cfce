import sys
from pathlib import Path

# Tests import their factories as a plain module.
sys.path.insert(0, str(Path(__file__).parent))


# -- a real S3 server on 127.0.0.1 (moto's), for the object-storage tests ----------------------

import itertools  # noqa: E402
import socket  # noqa: E402
from types import SimpleNamespace  # noqa: E402

import pytest  # noqa: E402

_buckets = itertools.count()


@pytest.fixture(scope="session")
def s3_endpoint():
    """``http://127.0.0.1:PORT`` of a moto S3 server that lives for the test session."""
    import logging

    server_mod = pytest.importorskip("moto.server", reason="moto[server] is a dev dependency")
    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # a line per request otherwise
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.stop()


@pytest.fixture
def s3(s3_endpoint, monkeypatch, tmp_path):
    """A fresh bucket on the session's S3 server, with the endpoint and credentials in the
    environment the way users pass them (``AWS_ENDPOINT_URL``...), and a private shard cache.
    ``s3.uri("x")`` is ``s3://BUCKET/x``; ``s3.env`` the variables, for subprocesses and Ray."""
    import boto3

    env = {
        "AWS_ENDPOINT_URL": s3_endpoint,
        "AWS_ACCESS_KEY_ID": "test",
        "AWS_SECRET_ACCESS_KEY": "test",
        "AWS_DEFAULT_REGION": "us-east-1",
        "POSECONVGRU_CACHE": str(tmp_path / "shard-cache"),
    }
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    import re

    name = re.sub(r"[^a-z0-9]+", "-", tmp_path.name[-20:].lower()).strip("-")
    bucket = f"test-{next(_buckets)}-{name}"
    boto3.client("s3", endpoint_url=s3_endpoint).create_bucket(Bucket=bucket)
    return SimpleNamespace(
        endpoint=s3_endpoint,
        bucket=bucket,
        env=env,
        uri=lambda path="": f"s3://{bucket}/{path}".rstrip("/"),
        client=boto3.client("s3", endpoint_url=s3_endpoint),
    )
