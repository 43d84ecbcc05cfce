"""End to end through the installed commands: ingest synth -> ingest kitti -> trainer.main."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from core.store import ClipStore

CONFIG = str(Path(__file__).resolve().parents[1] / "configs" / "cpu-demo.toml")


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_synth_ingest_train(tmp_path):
    kitti, store, rundir = tmp_path / "kitti", tmp_path / "store", tmp_path / "run"
    r = run(
        "-m",
        "ingest.cli",
        "synth",
        "--out",
        str(kitti),
        "--sequences",
        "2",
        "--frames",
        "13",
        "--size",
        "96x72",
        "-q",
    )
    assert r.returncode == 0, r.stderr
    r = run(
        "-m",
        "ingest.cli",
        "kitti",
        str(kitti),
        "--out",
        str(store),
        "-q",
        "--frames-per-shard",
        "5",
    )
    assert r.returncode == 0, r.stderr
    assert "wrote 26 frames of 2 sequence(s)" in r.stdout
    s = ClipStore.open(store, verify=True)
    assert s.sequences == ["00", "01"] and s.has_poses("00") and len(s.manifest.shards) == 6
    r = run(
        "-m", "trainer.main", "--config", CONFIG, "--store", str(store),
        "--run-dir", str(rundir), "--epochs", "2",
        "--set", "model.image_width=96", "--set", "model.image_height=72", "--set", "model.width=0.0625",
        "--set", 'data.train_sequences=["00"]', "--set", 'data.val_sequences=["01"]', "--set", "data.num_workers=0",
        # the demo config's eval.db is demo-out/eval.sqlite, relative: in the checkout
        "--set", f"eval.db={json.dumps(str(tmp_path / 'eval.sqlite'))}",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in (rundir / "metrics.jsonl").read_text().splitlines()]
    assert [row["epoch"] for row in rows if row["kind"] == "epoch"] == [0, 1]
    assert (rundir / "epoch_0001" / "meta.json").is_file()


def test_ingest_help_lists_commands(tmp_path):
    r = run("-m", "ingest.cli", "--help")
    assert (
        r.returncode == 0
        and "kitti" in r.stdout
        and "synth" in r.stdout
        and "examples:" in r.stdout
    )
    r = run("-m", "ingest.cli", "synth", "--out", str(tmp_path / "x"), "--size", "10x10", "-q")
    assert r.returncode == 1 and r.stderr.startswith("ingest synth: error:")
    assert not (tmp_path / "x").exists()
