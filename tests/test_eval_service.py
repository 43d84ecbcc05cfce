"""``evaluate serve``: every checkpoint scored exactly once, across restarts and racing services."""

import json
import math
import subprocess
import sys

from factories import make_store
from trainer_setup import tiny_config

from core.evaldb import EvalDB
from deploy.evaluate.service import serve
from trainer.loop import LocalContext, run


def trained_run(tmp_path, epochs=3):
    # v: 130 frames at ~1 m each, long enough for 100 m KITTI segments
    store = make_store(tmp_path / "store", {"a": 40, "b": 40, "v": 130}, width=72, height=72)
    cfg = tiny_config(store, tmp_path / "run", f"epochs={epochs}")
    run(cfg, LocalContext(tmp_path / "run"), log=lambda s: None)
    return tmp_path / "run"


def test_scores_each_checkpoint_once_and_marks_the_best(tmp_path):
    rundir = trained_run(tmp_path)
    said = []
    first = serve(rundir, tmp_path / "eval.sqlite", once=True, log=said.append)
    assert first.scored == [0, 1, 2] and not first.failed
    again = serve(rundir, tmp_path / "eval.sqlite", once=True, log=said.append)
    assert again.scored == [] and again.skipped == 3  # a restart scores nothing twice
    db = EvalDB(tmp_path / "eval.sqlite")
    rows = db.scores("run")
    assert [(r["epoch"], r["sequence"]) for r in rows] == [(0, "v"), (1, "v"), (2, "v")]
    assert all(r["segments"] > 0 and 0 < r["t_rel"] < math.inf for r in rows)  # NaN, inf fail
    best = db.best_epoch("run")
    assert best[0] == min(rows, key=lambda r: r["t_rel"])["epoch"]
    assert any("best epoch" in s for s in said)
    assert any(" v t_rel " in s and "% (scale-aligned " in s and "scale fit x" in s for s in said)
    assert all(0 < r["t_rel_scale_aligned"] < math.inf and 0 < r["scale_fit"] < math.inf for r in rows)  # fmt: skip
    assert (rundir / "eval" / "epoch_0002" / "v.txt").is_file()


def test_a_broken_checkpoint_is_recorded_failed_and_not_retried(tmp_path, monkeypatch):
    from deploy.evaluate import service

    monkeypatch.setattr(service, "ARRIVAL_WAITS_S", (0.05, 0.1))
    rundir = trained_run(tmp_path, epochs=2)
    state = rundir / "epoch_0001" / "state.pt"
    state.write_bytes(state.read_bytes()[:1000])
    r = serve(rundir, tmp_path / "db.sqlite", once=True, log=lambda s: None)
    assert r.scored == [0] and r.failed == [1]
    (bad,) = [c for c in EvalDB(tmp_path / "db.sqlite").checkpoints() if c["status"] == "failed"]
    assert bad["epoch"] == 1 and "truncated" in bad["error"] and "after 3 tries" in bad["error"]
    assert serve(rundir, tmp_path / "db.sqlite", once=True, log=lambda s: None).failed == []


def test_two_racing_services_score_each_checkpoint_once(tmp_path):
    rundir = trained_run(tmp_path)
    cmd = [sys.executable, "-m", "deploy.evaluate.cli", "serve", str(rundir), "--db",
           str(tmp_path / "race.sqlite"), "--once"]  # fmt: skip
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs)
    scored = [line for out in outs for line in out.splitlines() if " epoch " in line and "t_rel" in line and "best" not in line]  # fmt: skip
    assert len(scored) == 3  # three checkpoints, scored once between the two services
    ck = EvalDB(tmp_path / "race.sqlite").checkpoints("run")
    assert [c["status"] for c in ck] == ["done"] * 3
    assert json.dumps(ck)  # plain rows


def test_a_checkpoint_still_arriving_is_waited_for_not_failed(tmp_path, monkeypatch):
    """meta.json before state.pt is whole (Ray copies a checkpoint's files in no set order):
    the service looks again after a wait instead of recording a failure it never retries."""
    import threading

    from deploy.evaluate import service

    monkeypatch.setattr(service, "ARRIVAL_WAITS_S", (0.3, 0.6, 1.2, 2.4))
    rundir = trained_run(tmp_path, epochs=1)
    state = rundir / "epoch_0000" / "state.pt"
    whole = state.read_bytes()
    state.write_bytes(whole[: len(whole) // 2])  # half copied
    done = threading.Timer(0.5, state.write_bytes, args=(whole,))  # the copy finishes
    done.start()
    try:
        r = serve(rundir, tmp_path / "db.sqlite", once=True, log=lambda s: None)
    finally:
        done.join()
    assert r.scored == [0] and r.failed == []


OLD_SCHEMA = """
CREATE TABLE checkpoints (
    run TEXT NOT NULL, epoch INTEGER NOT NULL, sha256 TEXT NOT NULL, path TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('claimed', 'done', 'failed')),
    worker TEXT, claimed_at REAL, finished_at REAL, error TEXT,
    PRIMARY KEY (run, epoch, sha256)
);
CREATE TABLE scores (
    run TEXT NOT NULL, epoch INTEGER NOT NULL, sha256 TEXT NOT NULL, sequence TEXT NOT NULL,
    t_rel REAL, r_rel REAL, ate REAL, segments INTEGER, metrics TEXT, time REAL,
    PRIMARY KEY (run, epoch, sha256, sequence)
);
"""


def test_an_old_database_gains_the_scale_columns(tmp_path):
    import sqlite3

    from core import evaldb

    path = tmp_path / "old.sqlite"
    con = sqlite3.connect(path)
    con.executescript(OLD_SCHEMA)  # what the eval service wrote before the scale view
    con.execute("INSERT INTO checkpoints VALUES ('run', 0, 'aa', 'p', 'done', 'w', 1, 2, NULL)")
    con.execute(
        "INSERT INTO scores VALUES ('run', 0, 'aa', 'v', 7.5, 3.0, 1.2, 4, ?, 5.0)",
        (json.dumps({"sequence": "v", "t_rel": 7.5}),),
    )
    con.commit()
    con.close()
    db = EvalDB(path)
    assert db.con.execute("PRAGMA user_version").fetchone()[0] == evaldb.SCHEMA_VERSION
    (old,) = db.scores("run")
    assert old["t_rel"] == 7.5 and old["t_rel_scale_aligned"] is None and old["scale_fit"] is None
    assert old["split"] == "validation"  # version 2: what every row before the split was
    assert db.claim("run", 1, "bb", "p")
    db.record("run", 1, "bb", [{"sequence": "v", "t_rel": 9.0, "r_rel": 2.0, "ate": 1.0,
                                "segments": 4, "t_rel_scale_aligned": 4.0, "scale_fit": 1.6}])  # fmt: skip
    new = db.scores("run")[1]
    assert (new["t_rel"], new["t_rel_scale_aligned"], new["scale_fit"]) == (9.0, 4.0, 1.6)
    assert db.best_epoch("run") == (0, 7.5)  # selection stays on the metric-scale t_rel
    db.close()
    again = EvalDB(path)  # migrated once: opening it again changes nothing
    assert evaldb.migrate(again.con) == evaldb.SCHEMA_VERSION
    assert evaldb.columns(again.con, "scores").count("scale_fit") == 1
    assert len(again.scores("run")) == 2
    again.close()
