"""Helpers for the tests that start Ray nodes with `ray start` (test_cluster_s3, test_trainer_job):
free ports, the cluster's token, starting a node (again, where it did not come up), and stopping
only the nodes a test started."""

from __future__ import annotations

import os
import re
import secrets
import shutil
import socket
import subprocess
import time
import warnings
from pathlib import Path

_GIVEN: set[int] = set()  # every port free_port has handed out in this process


def free_port() -> int:
    """A port free on 127.0.0.1 now and not handed out before by this process: the kernel may
    give a port just released by one bind to the next, and `ray start` refuses two of its
    components on one port (seen: the GCS and the dashboard agent's gRPC both on 42221)."""
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _GIVEN:
            _GIVEN.add(port)
            return port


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


def start_node(
    cmd: list[str],
    env: dict[str, str],
    temp: Path,
    attempts: int = 3,
    pause_s: float = 5,
    gcs_port: int | None = None,
) -> None:
    """Run `ray start` (``cmd``, whose node keeps its files in ``temp``) until the node comes up.

    `ray start` gives a node's raylet a fixed 30 s to register with the GCS (ray/_private/node.py)
    and reports any raylet that does not as "timed out during startup": one that cannot bind its
    port (stop 22's CI, most likely; see free_port) or one slow to start on a loaded machine. A
    failed try's processes are stopped and it is tried again, with a warning that carries the
    node's own logs; the last failure fails with them. For a head, ``gcs_port`` (its own) also
    stops the Ray client server a failed try may have left on its port; a worker node's is left
    out, as matching the GCS address would stop the head."""
    for attempt in range(1, attempts + 1):
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
        if done.returncode == 0:
            return
        said = f"{done.stdout[-1500:]}\n{done.stderr[-1500:]}\n{node_logs(temp)}"
        stop_nodes([temp], gcs_port)  # this node's processes only: a cluster's head stays up
        if attempt == attempts:
            raise AssertionError(f"{cmd[:3]}... failed {attempts} times; the last:\n{said}")
        warnings.warn(f"`ray start` try {attempt} failed, trying again:\n{said}", stacklevel=2)
        time.sleep(pause_s * attempt)


def node_logs(temp: Path, chars: int = 2000) -> str:
    """The ends of the raylet's and the GCS's logs of the node that keeps its files in ``temp``."""
    logs = temp / "session_latest" / "logs"
    out = []
    for name in ("raylet.out", "raylet.err", "gcs_server.out", "gcs_server.err"):
        try:
            text = (logs / name).read_text(errors="replace")
        except OSError:
            continue
        if text.strip():
            out.append(f"--- {logs / name} (end) ---\n{text[-chars:]}")
    return "\n".join(out) or f"(no raylet or GCS log under {logs})"


def stop_nodes(temps: list[Path], gcs_port: int | None = None) -> None:
    """Stop the processes of the cluster whose nodes were started with these temp dirs and
    whose GCS listens on ``gcs_port``, and only those, then remove the dirs: `ray stop` would
    stop every Ray on the machine. A node's processes name its temp dir in their command line,
    or have a parent that does; the Ray client server, which `ray start --head` daemonises on
    its own, names only the GCS address. Without ``gcs_port``, only the processes that name
    these temp dirs (a worker node's)."""
    import psutil

    gcs = re.compile(rf"--(gcs-)?address=\S+:{gcs_port}(\s|$)") if gcs_port else None
    ours = []
    for p in psutil.process_iter(["cmdline"]):
        try:
            line = " ".join(p.info["cmdline"] or [])
        except (psutil.Error, TypeError):
            continue
        if any(str(t) in line for t in temps) or (gcs and gcs.search(line)):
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
