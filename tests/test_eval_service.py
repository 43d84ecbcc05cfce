"""``evaluate serve``: every checkpoint scored exactly once, across restarts and racing services."""

import json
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
    assert all(r["segments"] > 0 and r["t_rel"] > 0 for r in rows)
    best = db.best_epoch("run")
    assert best[0] == min(rows, key=lambda r: r["t_rel"])["epoch"]
    assert any("best epoch" in s for s in said)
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
