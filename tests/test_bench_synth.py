"""bench/synth.py compares like with like: the same world family on both sides, and the output
check compares the frames both sides write (an MCAP log message by message)."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import pytest

from ingest.mcap.writer import write_camera_log

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def synth():
    sys.path.insert(0, str(ROOT / "bench"))  # the benches import each other as top-level modules
    try:
        yield importlib.import_module("synth")
    finally:
        sys.path.remove(str(ROOT / "bench"))


def _tree_without_worlds(tmp_path: Path) -> Path:
    """A stand-in for a revision before the world families: its CLI has no --world."""
    (tmp_path / "old" / "ingest").mkdir(parents=True)
    (tmp_path / "old" / "ingest" / "cli.py").write_text('p.add_argument("--size")\n')
    return tmp_path / "old"


def test_this_tree_renders_the_baselines_world(synth, tmp_path):
    old = _tree_without_worlds(tmp_path)
    assert synth.world_args(old, "classic") == []  # its only world
    mine = synth.world_args(ROOT, "classic")
    assert mine == ["--world", "classic"]  # not this tree's default (train)
    cmds, _ = synth.stage_commands(tmp_path / "out", 0.02, mine)
    assert all(c[c.index("--world") + 1] == "classic" for c in cmds)
    with pytest.raises(SystemExit, match="renders only the classic world"):
        synth.world_args(old, "train")


def test_mcap_logs_compare_by_message_not_by_metadata(synth, tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (16, 32, 3), dtype=np.uint8) for _ in range(3)]
    t = np.arange(3, dtype=np.int64) * 100_000_000
    write_camera_log(tmp_path / "a.mcap", frames, t)
    write_camera_log(tmp_path / "b.mcap", frames, t, metadata={"sequence": {"world": "classic"}})
    write_camera_log(tmp_path / "c.mcap", [frames[0], frames[2], frames[1]], t)
    a, b, c = (synth.mcap_digest(tmp_path / f"{k}.mcap") for k in "abc")
    assert (tmp_path / "a.mcap").read_bytes() != (tmp_path / "b.mcap").read_bytes()
    assert a == b  # the same messages: only the metadata record differs
    assert a != c  # other frames
