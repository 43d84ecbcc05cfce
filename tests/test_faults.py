"""The fault sweep: commands killed with SIGKILL at random points, then run again.

For each command, an uninterrupted run gives the reference content; then, per trial, the
command is started afresh on its own copy, SIGKILLed (with its worker processes) at a random
time between the reference's first written file and its end (seeded: the same points every
run), checked for anything half-written that looks
complete, and run again to the end; the rerun's content must equal the reference's.
Content: ingest = the manifest's shard list (paths, sizes, sha256, row CRCs) and sequences;
training = every tensor of the last checkpoint; evaluate serve = the eval database's rows;
deploy infer = the output files' bytes. The table of docs/reliability.md comes from this
module (``FAULT_TABLE=path pytest tests/test_faults.py`` writes it).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from factories import make_images, make_kitti, make_poses, make_store
from trainer_setup import tiny_config

from core.store import ClipStore
from trainer import checkpoint as ckpt
from trainer.config import save_config

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
TRIALS = 5
RESULTS: list[dict] = []


def _start(args: list[str], cwd: Path) -> subprocess.Popen:
    """``python -m ...args`` in ``cwd``, in a session of its own (killed as a group)."""
    return subprocess.Popen(
        [sys.executable, "-m", *args], cwd=cwd, env={**os.environ, "PYTHONPATH": str(ROOT)},
        start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip


def _camera_log(path: Path, n: int, size: int | tuple[int, int], seed: int, **kw) -> None:
    """An MCAP camera log of ``n`` random frames with poses at 10 Hz."""
    from ingest.mcap.writer import write_camera_log

    w, h = (size, size) if isinstance(size, int) else size
    stamps = 1_700_000_000_000_000_000 + np.arange(n) * 100_000_000
    write_camera_log(path, make_images(n, w, h, seed=seed), stamps,
                     poses=make_poses(n, seed=seed), **kw)  # fmt: skip


def _run(args: list[str], cwd: Path, kill_after: float | None = None) -> tuple[int, bool]:
    """Run ``python -m ...args``; with ``kill_after``, SIGKILL it then (unless it ended first).
    Returns (exit status, whether it was killed)."""
    p = _start(args, cwd)
    if kill_after is None:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err.decode()[-2000:]
        return 0, False
    try:
        p.wait(timeout=kill_after)
        return p.returncode, False
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)  # the command and its worker processes, as an OOM
        p.wait()  # kill or a lost node takes them: no orphan writes on beside the rerun
        return p.returncode, True


def sweep(name: str, setup, command, content, looks_complete_ok, seed: int) -> None:
    """``setup(dir)`` prepares inputs in ``dir``; ``command(dir)`` is the argument list;
    ``content(dir)`` what must match; ``looks_complete_ok(dir)`` asserts that whatever a
    killed run left that claims to be complete is (raises otherwise)."""
    base = Path(os.environ["FAULT_TMP"]) / name
    shutil.rmtree(base, ignore_errors=True)
    ref = base / "ref"
    setup(ref)
    wall, first = _reference(command(ref), ref)
    expected = content(ref)
    rng = np.random.default_rng(seed)
    killed = same = wrote = 0
    for k in range(TRIALS):
        d = base / f"trial{k}"
        setup(d)
        before = _files(d)
        # Between the reference's first written file and its end: kills land while the
        # command writes, not while Python imports torch.
        _, was_killed = _run(command(d), d, kill_after=float(rng.uniform(first, 0.98 * wall)))
        killed += was_killed
        wrote += was_killed and _files(d) != before  # cut while writing, not while importing
        looks_complete_ok(d)
        _run(command(d), d)
        got = content(d)
        same += got == expected
        assert got == expected, f"{name}: trial {k} (killed: {was_killed}) differs after rerun"
    RESULTS.append({"command": name, "trials": TRIALS, "killed mid-run": killed,
                    "killed after writing began": wrote, "identical after rerun": same,
                    "reference s (writing from)": f"{wall:.1f} ({first:.1f})"})  # fmt: skip


def _reference(args: list[str], cwd: Path) -> tuple[float, float]:
    """Run to the end; (wall seconds, seconds until the first file under ``cwd`` changed)."""
    before, first = _files(cwd), None
    t0 = time.perf_counter()
    p = _start(args, cwd)
    while p.poll() is None:
        if first is None and _files(cwd) != before:
            first = time.perf_counter() - t0
        time.sleep(0.01)
    wall = time.perf_counter() - t0
    assert p.returncode == 0, p.stderr.read().decode()[-2000:]
    return wall, min(first if first is not None else 0.5 * wall, 0.9 * wall)


def _files(d: Path) -> dict[str, int]:
    """Size of each file under ``d``, read while a command may be writing there: a file or
    folder renamed or removed between the listing and its stat (``log.json.tmp`` ->
    ``log.json``) is left out (os.walk skips a folder that is gone; pathlib's rglob raises)."""
    sizes = {}
    for top, _, names in os.walk(d):
        for name in names:
            path = Path(top, name)
            try:
                sizes[str(path.relative_to(d))] = path.stat().st_size
            except FileNotFoundError:
                continue
    return sizes


@pytest.fixture(scope="module", autouse=True)
def fault_tmp(tmp_path_factory):
    os.environ["FAULT_TMP"] = str(tmp_path_factory.mktemp("faults"))
    yield
    out = os.environ.get("FAULT_TABLE")
    if out and RESULTS:
        keys = list(RESULTS[0])
        rows = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
        rows += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in RESULTS]
        Path(out).write_text("\n".join(rows) + "\n")


# --------------------------------------------------------------------------------------------
# Ingest


def _store_content(d: Path) -> dict:
    m = json.loads((d / "store" / "manifest.json").read_text())
    for meta in m["sequences"].values():  # where the source lay (each trial has its own copy)
        meta.pop("source")
        meta["extra"].pop("source_key", None)
    return {"shards": m["shards"], "sequences": m["sequences"]}


def _store_whole_if_listed(d: Path) -> None:
    if (d / "store" / "manifest.json").exists():  # a manifest means complete: verify it all
        ClipStore.open(d / "store", verify=True)


def test_ingest_kitti_killed_at_random_points():
    def setup(d):
        make_kitti(d / "src", {"00": 60, "01": 50}, width=96, height=48)

    sweep(
        "ingest kitti",
        setup,
        lambda d: [
            "ingest.cli",
            "kitti",
            str(d / "src"),
            "--out",
            str(d / "store"),
            "-q",
            "--frames-per-shard",
            "8",
            "--workers",
            "1",
        ],  # fmt: skip
        _store_content,
        _store_whole_if_listed,
        seed=1,
    )


@pytest.mark.parametrize("workers", [1, 2])
def test_ingest_mcap_killed_at_random_points(workers):
    def setup(d):
        d.mkdir(parents=True)
        _camera_log(d / "log.mcap", 120, (96, 48), seed=2, chunk_size=30_000)

    sweep(
        f"ingest mcap ({workers} worker{'s' if workers > 1 else ''})",
        setup,
        lambda d: [
            "ingest.cli",
            "mcap",
            str(d / "log.mcap"),
            "--out",
            str(d / "store"),
            "-q",
            "--frames-per-shard",
            "8",
            "--workers",
            str(workers),
        ],  # fmt: skip
        _store_content,
        _store_whole_if_listed,
        seed=2 + workers,
    )


# --------------------------------------------------------------------------------------------
# Training (the driver: --local, one process), the eval service, inference


def _training_setup(d: Path) -> None:
    store = make_store(d / "store", {"a": 40, "b": 40, "v": 60}, width=72, height=72, moving=True)
    cfg = tiny_config(store, d / "run", "epochs=4", "seed=3")
    save_config(cfg, d / "train.toml")


def _last_weights(d: Path) -> dict:
    last = ckpt.listed(d / "run")[0]
    state = ckpt.load(last)
    return {"epoch": state["epoch"],
            "model": {k: v.numpy().tobytes() for k, v in state["model"].items()}}  # fmt: skip


def _checkpoints_whole(d: Path) -> None:
    for c in ckpt.listed(d / "run") if (d / "run").exists() else []:
        try:
            ckpt.read_meta(c)
        except ckpt.CheckpointError:
            continue  # no meta.json: visibly incomplete, every reader skips it
        ckpt.load(c)  # meta.json present: the checkpoint must be whole


def test_training_driver_killed_at_random_points():
    sweep(
        "train --local (the driver)",
        _training_setup,
        lambda d: ["trainer.main", "--config", str(d / "train.toml"), "--local", "-q"],
        _last_weights,
        _checkpoints_whole,
        seed=7,
    )


def _trained(d: Path) -> None:
    """A finished tiny run (trained once, copied for every trial: only the service is cut)."""
    src = Path(os.environ["FAULT_TMP"]) / "trained"
    if not (src / "run").exists():
        _training_setup(src)
        _run(["trainer.main", "--config", str(src / "train.toml"), "--local", "-q"], src)
    shutil.copytree(src, d)


def _db_rows(d: Path) -> dict:
    con = sqlite3.connect(d / "eval.sqlite")
    try:
        scores = con.execute(
            "SELECT epoch, sha256, sequence, t_rel, r_rel, ate, segments FROM scores ORDER BY "
            "epoch, sequence"
        ).fetchall()
        status = con.execute("SELECT epoch, status FROM checkpoints ORDER BY epoch").fetchall()
    finally:
        con.close()
    return {"scores": scores, "status": status}


def _db_consistent(d: Path) -> None:
    if not (d / "eval.sqlite").exists():
        return
    con = sqlite3.connect(d / "eval.sqlite")
    tables = {name for (name,) in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    con.close()
    if not tables:  # killed between creating the file and its schema: it claims nothing
        return
    assert tables >= {"checkpoints", "scores"}, f"half a schema: {sorted(tables)}"
    rows = _db_rows(d)  # a 'done' checkpoint has its scores (one transaction)
    done = {e for e, s in rows["status"] if s == "done"}
    assert done <= {e for e, *_ in rows["scores"]}


def test_evaluate_serve_killed_at_random_points():
    sweep(
        "evaluate serve --once",
        _trained,
        lambda d: [
            "deploy.evaluate.cli",
            "serve",
            str(d / "run"),
            "--db",
            str(d / "eval.sqlite"),
            "--once",
        ],  # fmt: skip
        _db_rows,
        _db_consistent,
        seed=11,
    )


def _package(d: Path) -> None:
    src = Path(os.environ["FAULT_TMP"]) / "package"
    if not (src / "pkg").exists():
        _trained(src / "t")
        last = ckpt.listed(src / "t" / "run")[0]
        _run(["deploy.cli", "export", str(last), "--format", "onnx", "--out", str(src / "pkg")],
             src)  # fmt: skip
        _camera_log(src / "drive.mcap", 150, 72, seed=5)
    d.mkdir(parents=True)
    shutil.copytree(src / "pkg", d / "pkg")
    shutil.copy(src / "drive.mcap", d / "drive.mcap")


def _outputs(d: Path) -> dict:
    out = d / "out"
    files = sorted(p for p in out.iterdir() if p.is_file() and p.name != "summary.json")
    summary = json.loads((out / "summary.json").read_text())
    for key in ("seconds", "frames_per_s", "outputs", "source", "model"):
        summary.pop(key)  # timings and absolute paths differ between runs
    return {"files": {p.name: p.read_bytes() for p in files}, "summary": summary}


def _no_short_outputs(d: Path) -> None:
    out = d / "out"
    for p in [*out.glob("*.txt"), *out.glob("*.tum")] if out.exists() else []:
        assert len(p.read_text().splitlines()) == 150, f"{p} is cut short"  # whole or absent
    for p in out.glob("*.mcap") if out.exists() else []:  # written as .tmp, renamed when whole
        from mcap.reader import make_reader

        with open(p, "rb") as f:
            assert make_reader(f).get_summary() is not None, f"{p} has no summary: cut short"


def test_deploy_infer_killed_at_random_points():
    sweep(
        "deploy infer --mcap-out",
        _package,
        lambda d: [
            "deploy.cli",
            "infer",
            str(d / "pkg"),
            str(d / "drive.mcap"),
            "--out",
            str(d / "out"),
            "--mcap-out",
            "--fov",  # the log has no calibration topic
            "60",
            "-q",
        ],  # fmt: skip
        _outputs,
        _no_short_outputs,
        seed=13,
    )
