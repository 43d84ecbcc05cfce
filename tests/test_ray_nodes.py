"""tests/ray_nodes.start_node, without Ray: a `ray start` stand-in that fails is tried again
with its node's logs in the warning, and one that keeps failing fails with them."""

import sys

import pytest
from ray_nodes import free_port, start_node

# A stand-in for `ray start`: it leaves a raylet log in the node's temp dir, as a raylet that
# did not register would, and fails while the count in ``tries`` is below ``ok_at``.
STAND_IN = """
import pathlib, sys
temp, tries, ok_at = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), int(sys.argv[3])
n = int(tries.read_text()) + 1 if tries.exists() else 1
tries.write_text(str(n))
logs = temp / "session_latest" / "logs"
logs.mkdir(parents=True, exist_ok=True)
(logs / "raylet.err").write_text(f"raylet try {n}: could not register with the GCS")
sys.exit(0 if n >= ok_at else 1)
"""


def _cmd(tmp_path, ok_at):
    temp, tries = tmp_path / "node", tmp_path / "tries"
    return [sys.executable, "-c", STAND_IN, str(temp), str(tries), str(ok_at)], temp, tries


def test_a_node_that_fails_once_is_started_again_with_its_logs_in_the_warning(tmp_path):
    cmd, temp, tries = _cmd(tmp_path, ok_at=2)
    with pytest.warns(UserWarning, match="try 1 failed") as said:
        start_node(cmd, {}, temp, attempts=3, pause_s=0)
    assert tries.read_text() == "2"
    assert "raylet try 1: could not register with the GCS" in str(said[0].message)
    assert "raylet.err" in str(said[0].message)


def test_a_node_that_keeps_failing_fails_with_the_last_tries_logs(tmp_path):
    cmd, temp, tries = _cmd(tmp_path, ok_at=99)
    with pytest.warns(UserWarning), pytest.raises(AssertionError, match="failed 2 times") as e:
        start_node(cmd, {}, temp, attempts=2, pause_s=0)
    assert tries.read_text() == "2" and "raylet try 2: could not register" in str(e.value)
    assert not temp.exists()  # the failed node's files are gone, as after stop_nodes


def test_free_ports_are_never_handed_out_twice():
    ports = [free_port() for _ in range(200)]
    assert len(set(ports)) == len(ports)
