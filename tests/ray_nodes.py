"""Helpers for the tests that start Ray nodes with `ray start` (test_cluster_s3, test_trainer_job):
free ports, the cluster's token, and stopping only the nodes a test started."""

from __future__ import annotations

import os
import re
import secrets
import shutil
import socket
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def node_ports() -> list[str]:
    """`ray start` flags for every port a node would take by default, each chosen free: two
    raylets on one host, or a stray Ray elsewhere on the machine, cannot collide."""
    return [f"--dashboard-agent-listen-port={free_port()}",
            f"--dashboard-agent-grpc-port={free_port()}", f"--metrics-export-port={free_port()}",
            f"--runtime-env-agent-port={free_port()}", f"--node-manager-port={free_port()}",
            f"--object-manager-port={free_port()}"]  # fmt: skip


def cluster_env(base: dict[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: this process's environment) with a token of the test's own cluster.

    Ray 2.61 runs every cluster with token authentication: `ray start --head` refuses to start
    without a token, and every node and client must hold the same one. Given as
    ``RAY_AUTH_TOKEN`` (as KubeRay gives it), not a ``~/.ray/auth_token`` that nodes meant to
    share nothing would share, or that an earlier local ``ray.init()`` happened to leave."""
    env = {k: v for k, v in (os.environ if base is None else base).items()
           if not k.startswith("RAY_AUTH")}  # fmt: skip
    return env | {"RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "token",
                  "RAY_AUTH_TOKEN": secrets.token_hex(32)}  # fmt: skip


def stop_nodes(temps: list[Path], gcs_port: int) -> None:
    """Stop the processes of the cluster whose nodes were started with these temp dirs and
    whose GCS listens on ``gcs_port``, and only those, then remove the dirs: `ray stop` would
    stop every Ray on the machine. A node's processes name its temp dir in their command line,
    or have a parent that does; the Ray client server, which `ray start --head` daemonises on
    its own, names only the GCS address."""
    import psutil

    gcs = re.compile(rf"--(gcs-)?address=\S+:{gcs_port}(\s|$)")
    ours = []
    for p in psutil.process_iter(["cmdline"]):
        try:
            line = " ".join(p.info["cmdline"] or [])
        except (psutil.Error, TypeError):
            continue
        if any(str(t) in line for t in temps) or gcs.search(line):
            ours.append(p)
    procs = {p.pid: p for p in ours}
    for p in ours:
        try:
            procs.update({c.pid: c for c in p.children(recursive=True)})
        except psutil.Error:
            pass
    for p in procs.values():
        try:
            p.terminate()
        except psutil.Error:
            pass
    _, alive = psutil.wait_procs(list(procs.values()), timeout=15)
    for p in alive:
        try:
            p.kill()
        except psutil.Error:
            pass
    for t in temps:
        shutil.rmtree(t, ignore_errors=True)
