"""Damaged state files are named errors (or, where that is safe, rebuilt with a line saying so):
the eval database, a run's metrics.jsonl, checkpoint meta.json, ingest's resume state. Each
through the real command: exit 1 and one line on stderr naming the file (and line) and what to
do, no traceback, and the damaged file left as it was; or, where the rule is to rebuild, exit 0
with a line naming the file and a result equal to an undamaged run's."""

from __future__ import annotations

import json
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from factories import make_kitti
from trainer_setup import tiny_config, tiny_store

from core import evaldb
from core.evaldb import EvalDB
from deploy.evaluate.cli import main as evaluate
from ingest.cli import main as ingest
from trainer import checkpoint as ckpt
from trainer.config import save_config
from trainer.main import main as trainer
from trainer.runlog import read_records

ROOT = Path(__file__).resolve().parents[1]


def _one_line(err: str, *words: str) -> str:
    """The one line ``err`` holds, checked to name each of ``words``."""
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


# -- the eval database ------------------------------------------------------------------------


def _not_sqlite(path: Path) -> bytes:
    data = b"run,epoch,t_rel\ngru,3,1.25\n" * 40  # a CSV given as --db
    path.write_bytes(data)
    return data


def test_serve_on_a_file_that_is_not_sqlite_is_one_line_from_the_real_command(tmp_path):
    """The reported case, as a user runs it: no sqlite3.DatabaseError traceback."""
    (tmp_path / "run").mkdir()
    data = _not_sqlite(tmp_path / "bad.sqlite")
    cmd = [sys.executable, "-m", "deploy.evaluate.cli", "serve", "run", "--db", "bad.sqlite",
           "--once"]  # fmt: skip
    p = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})  # fmt: skip
    assert p.returncode == 1, p.stderr
    line = _one_line(p.stderr, "bad.sqlite", "not an SQLite database", "move it aside")
    assert line.startswith("evaluate serve: error: ")
    assert (tmp_path / "bad.sqlite").read_bytes() == data  # left for its owner to look at


@pytest.mark.parametrize("command", ["serve", "report"])
def test_a_file_that_is_not_sqlite(tmp_path, capsys, command):
    (tmp_path / "run").mkdir()
    data = _not_sqlite(tmp_path / "bad.sqlite")
    args = [command, str(tmp_path / "run"), "--db", str(tmp_path / "bad.sqlite")]
    assert evaluate(args + (["--once"] if command == "serve" else [])) == 1
    _one_line(capsys.readouterr().err, str(tmp_path / "bad.sqlite"), "not an SQLite database")
    assert (tmp_path / "bad.sqlite").read_bytes() == data
    assert not (tmp_path / "run" / "report").exists()  # the report wrote nothing


def _dump(path: Path) -> list[str]:
    con = sqlite3.connect(path)
    try:
        return list(con.iterdump()) + [str(con.execute("PRAGMA user_version").fetchone()[0])]
    finally:
        con.close()


@pytest.mark.parametrize("command", ["serve", "report"])
def test_a_database_of_a_newer_schema_is_refused_untouched(tmp_path, capsys, command):
    (tmp_path / "run").mkdir()
    db = tmp_path / "eval.sqlite"
    EvalDB(db).close()
    con = sqlite3.connect(db)
    con.execute(f"PRAGMA user_version = {evaldb.SCHEMA_VERSION + 1}")  # a newer project's
    con.commit()
    con.close()
    before = _dump(db)
    args = [command, str(tmp_path / "run"), "--db", str(db)]
    assert evaluate(args + (["--once"] if command == "serve" else [])) == 1
    _one_line(capsys.readouterr().err, str(db), f"schema version {evaldb.SCHEMA_VERSION + 1}",
              f"newer than this code's {evaldb.SCHEMA_VERSION}")  # fmt: skip
    assert _dump(db) == before


def test_another_programs_database_is_refused_untouched(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    db = tmp_path / "places.sqlite"
    con = sqlite3.connect(db)
    con.executescript("CREATE TABLE scores (url TEXT, visits INTEGER); INSERT INTO scores "
                      "VALUES ('x', 3);")  # fmt: skip
    con.close()
    before = _dump(db)
    assert evaluate(["serve", str(tmp_path / "run"), "--db", str(db), "--once"]) == 1
    _one_line(capsys.readouterr().err, str(db), "not an eval database", "scores lacks column")
    assert _dump(db) == before  # no column added, no table created


def test_a_database_locked_past_the_timeout_is_named(tmp_path, capsys, monkeypatch):
    (tmp_path / "run").mkdir()
    db = tmp_path / "eval.sqlite"
    EvalDB(db).close()
    monkeypatch.setattr(evaldb, "BUSY_TIMEOUT_S", 0.3)  # the default (30 s) stays for users
    holder = sqlite3.connect(db, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")  # another process mid-write, for ever
    try:
        t0 = time.monotonic()
        assert evaluate(["serve", str(tmp_path / "run"), "--db", str(db), "--once"]) == 1
        assert time.monotonic() - t0 < 10
    finally:
        holder.rollback()
        holder.close()
    _one_line(capsys.readouterr().err, str(db), "locked", "0.3 s", "rerun when")
    assert evaldb.BUSY_TIMEOUT_S == 0.3 and EvalDB(db).timeout_s == 0.3  # the knob, unchanged
    monkeypatch.undo()
    assert EvalDB(db).timeout_s == 30.0


# -- a run's files: metrics.jsonl and checkpoint meta.json -----------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A run of one epoch through ``trainer.main --local`` (copied by each test)."""
    d = tmp_path_factory.mktemp("trained")
    cfg = tiny_config(tiny_store(d / "store"), d / "run", "epochs=1")
    save_config(cfg, d / "train.toml")
    assert trainer(["--config", str(d / "train.toml"), "--local", "-q"]) == 0
    return d


def _copy(trained: Path, tmp_path: Path) -> Path:
    d = tmp_path / "t"
    shutil.copytree(trained, d)
    # the config names the trained run's folders: point it at this copy's
    text = (d / "train.toml").read_text().replace(str(trained), str(d))
    (d / "train.toml").write_text(text)
    return d


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.mark.parametrize(
    "damage, said",
    [
        (b"epoch done, loss fine\n", "line 2: not JSON"),
        (b'["step", 3]\n', "line 2: a JSON list, not a record"),
        (b'{"kind": "epoch", "epoch": "0", "step": 10, "train_loss": 0.5}\n',
         "line 2: 'epoch' record: 'epoch' is '0', expected an integer"),
        (b'{"kind": "step", "epoch": 0, "step": 3, "loss": "low"}\n', "line 2: 'step' record: 'loss' is 'low', expected a number"),
    ],
)  # fmt: skip
def test_a_damaged_metrics_line_stops_a_resume_naming_the_line(
    trained, tmp_path, capsys, damage, said
):
    d = _copy(trained, tmp_path)
    log = d / "run" / "metrics.jsonl"
    lines = log.read_bytes().splitlines(keepends=True)
    log.write_bytes(lines[0] + damage + b"".join(lines[1:]))  # line 2, not the last one
    before = _files(d / "run")
    capsys.readouterr()
    assert trainer(["--config", str(d / "train.toml"), "--local", "-q", "--epochs", "2"]) == 1
    _one_line(capsys.readouterr().err, f"{log}: {said}", "move the file aside")
    after = _files(d / "run")
    after.pop("config.toml")  # rewritten at every start, as before
    before.pop("config.toml")
    assert after == before  # nothing trained, nothing appended, the damage left to look at


def test_a_damaged_metrics_line_of_a_uri_run_directory_is_named_by_its_uri(
    trained, tmp_path, capsys, monkeypatch
):
    """A run directory on storage (file:// is staged like s3://): the line names the run
    directory's file, not the local working copy."""
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))  # the working folder
    (tmp_path / "tmp").mkdir()
    d = _copy(trained, tmp_path)
    log = d / "run" / "metrics.jsonl"
    log.write_bytes(b"\x00garbage\n" + log.read_bytes())
    uri = f"file://{d / 'run'}"
    args = ["--config", str(d / "train.toml"), "--local", "-q", "--run-dir", uri]
    assert trainer(args) == 1
    _one_line(capsys.readouterr().err, f"{uri}/metrics.jsonl: line 1: not JSON")


def test_a_metrics_line_cut_by_a_kill_is_dropped_and_the_resume_goes_on(trained, tmp_path, capsys):
    """What a kill mid-append leaves: the rerun drops the cut line, says so, and appends after
    it at the same offset (a reader following the file by offset stays on line boundaries)."""
    d = _copy(trained, tmp_path)
    log = d / "run" / "metrics.jsonl"
    whole = log.read_bytes()
    log.write_bytes(whole + b'{"kind": "step", "epoch": 1, "st')
    size = log.stat().st_size
    assert trainer(["--config", str(d / "train.toml"), "--local", "-q", "--epochs", "2"]) == 0
    out = capsys.readouterr()
    assert "Traceback" not in out.err
    cut = whole.count(b"\n") + 1
    assert f"{log}: line {cut} was cut short" in out.out
    data = log.read_bytes()
    assert data[: len(whole)] == whole and data[len(whole) : size].strip() == b""
    assert data[size:].startswith(b'{"kind": "start"')
    records, end = read_records(log)
    assert end == len(data)
    assert [r["epoch"] for r in records if r["kind"] == "epoch"] == [0, 1]
    assert ckpt.read_meta(d / "run" / "epoch_0001")["epoch"] == 1


def test_the_report_names_a_damaged_metrics_line(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    ok = {"kind": "epoch", "epoch": 0, "step": 9, "train_loss": 0.5}
    (run / "metrics.jsonl").write_text(json.dumps(ok) + "\n{not json\n" + json.dumps(ok) + "\n")
    assert evaluate(["report", str(run), "--db", str(tmp_path / "eval.sqlite")]) == 1
    _one_line(capsys.readouterr().err, f"{run / 'metrics.jsonl'}: line 2: not JSON")
    assert not (run / "report").exists()


def test_a_metrics_line_being_appended_is_left_out_by_readers(tmp_path):
    log = tmp_path / "metrics.jsonl"
    rec = {"kind": "epoch", "epoch": 0, "step": 9, "train_loss": 0.5}
    log.write_text(json.dumps(rec) + "\n" + json.dumps(rec)[:20])
    assert read_records(log) == ([rec], len(json.dumps(rec)) + 1)
    log.write_text(json.dumps(rec) + "\n   \n" + json.dumps(rec))  # a dropped line; a whole last
    assert read_records(log)[0] == [rec, rec]


DAMAGED_META = {
    "cut short": b'{"format": 1, "epoch": 0, "step": 10',
    "fields missing": b'{"format": 1, "epoch": 0}',
    "sha256 not a digest": b'{"format": 1, "epoch": 0, "step": 10, "sha256": 7, "bytes": 5}',
}
SAID = {"cut short": "not JSON", "fields missing": "no 'step', 'sha256', 'bytes'",
        "sha256 not a digest": "'sha256' is 7, expected 64 hex digits"}  # fmt: skip


def test_a_damaged_meta_json_is_skipped_by_a_resume_which_trains_that_epoch_again(
    trained, tmp_path, capsys
):
    d = _copy(trained, tmp_path)
    meta_json = d / "run" / "epoch_0000" / "meta.json"
    meta_json.write_bytes(DAMAGED_META["fields missing"])
    capsys.readouterr()
    assert trainer(["--config", str(d / "train.toml"), "--local", "-q"]) == 0
    out = capsys.readouterr()
    assert "Traceback" not in out.err
    (said,) = [ln for ln in out.out.splitlines() if "skipping checkpoint" in ln]
    assert str(meta_json) in said and SAID["fields missing"] in said
    assert "use another epoch's" in said
    assert ckpt.load(d / "run" / "epoch_0000")["epoch"] == 0  # trained again, whole


@pytest.mark.parametrize("damage", DAMAGED_META)
def test_evaluate_checkpoint_names_a_damaged_meta_json(trained, tmp_path, capsys, damage):
    d = _copy(trained, tmp_path)
    meta_json = d / "run" / "epoch_0000" / "meta.json"
    meta_json.write_bytes(DAMAGED_META[damage])
    args = ["checkpoint", str(d / "run" / "epoch_0000"), "--store", str(d / "store"),
            "--out", str(tmp_path / "eval")]  # fmt: skip
    assert evaluate(args) == 1
    _one_line(capsys.readouterr().err, str(meta_json), SAID[damage], "use another epoch's")
    assert meta_json.read_bytes() == DAMAGED_META[damage]
    assert not (tmp_path / "eval").exists()


def test_serve_names_a_damaged_meta_json_and_scores_the_rest(trained, tmp_path, capsys):
    d = _copy(trained, tmp_path)
    run = d / "run"
    shutil.copytree(run / "epoch_0000", run / "epoch_0001")  # a second, whole checkpoint
    meta = json.loads((run / "epoch_0001" / "meta.json").read_text())
    (run / "epoch_0001" / "meta.json").write_text(json.dumps({**meta, "epoch": 1}))
    damaged = run / "epoch_0000" / "meta.json"
    damaged.write_text(json.dumps({k: v for k, v in meta.items() if k != "sha256"}))
    before = damaged.read_bytes()
    db = tmp_path / "eval.sqlite"
    assert evaluate(["serve", str(run), "--db", str(db), "--once", "--sequences", "v"]) == 0
    out = capsys.readouterr()
    assert "Traceback" not in out.err
    (said,) = [ln for ln in out.out.splitlines() if "epoch_0000" in ln]
    assert "skipped" in said and str(damaged) in said and "no 'sha256'" in said
    assert [c["epoch"] for c in EvalDB(db).checkpoints("run")] == [1]
    assert damaged.read_bytes() == before


# -- ingest's resume state (STORE/.ingest/NAME.json) ------------------------------------------


def _store_content(store: Path) -> dict:
    manifest = json.loads((store / "manifest.json").read_text())
    return {"shards": manifest["shards"], "sequences": manifest["sequences"]}


@pytest.mark.parametrize(
    "state",
    [b"\x00\x01binary", b'{"source_key": "3f2a', b'{"source_key": 5, "num_frames": 12}'],
    ids=["not JSON", "cut short", "wrong fields"],
)
def test_a_damaged_resume_state_restarts_that_sequence_and_says_so(tmp_path, capsys, state):
    src = make_kitti(tmp_path / "kitti", {"00": 12})
    args = ["kitti", str(src), "-q", "--workers", "1", "--frames-per-shard", "4", "--out"]
    assert ingest([*args, str(tmp_path / "ref")]) == 0
    store = tmp_path / "store"
    # What an interrupted run leaves: a shard renamed into place, and the plan file (damaged)
    (store / "shards" / "00").mkdir(parents=True)
    first = sorted((tmp_path / "ref" / "shards" / "00").iterdir())[0]
    shutil.copy(first, store / "shards" / "00" / first.name)
    (store / ".ingest").mkdir()
    (store / ".ingest" / "00.json").write_bytes(state)
    capsys.readouterr()
    assert ingest([*args, str(store)]) == 0
    out = capsys.readouterr()
    assert "Traceback" not in out.err
    (said,) = [ln for ln in out.out.splitlines() if ".ingest" in ln]
    assert f"{store}/.ingest/00.json: " in said and "sequence 00 was ingested afresh" in said
    assert _store_content(store) == _store_content(tmp_path / "ref")
    assert not (store / ".ingest").exists()  # committed: the plan is gone
    assert ingest(["verify", str(store)]) == 0
