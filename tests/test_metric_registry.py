"""``core.metric_registry``: a metric registered in one place (here) is computed, stored, shown
and tracked everywhere: ``evaluate poses``, the eval service and its database, the report,
nightly's regression check and the printers."""

import contextlib
import json
import sqlite3

import numpy as np
import pytest
import torch
from factories import make_poses, make_store
from trainer_setup import tiny_config

from core import metric_registry
from core.evaldb import EvalDB
from core.metric_registry import Metric, register_metric, unregister_metric
from core.store import ClipStore
from core.trajectory_io import read_kitti_poses, write_kitti_poses
from deploy.evaluate.cli import main

TOY = "toy_end_error"


def end_error(gt, est, result):
    """Distance between the last ground-truth and estimated positions (m; NaN without an
    estimate of the last frame)."""
    return float(np.linalg.norm(gt[-1, :3, 3] - est[-1, :3, 3]))


@pytest.fixture
def toy():
    """The toy metric, registered for one test and removed after it (other tests see the
    KITTI metrics only)."""
    metric = register_metric(Metric(name=TOY, unit="m", compute=end_error, digits=2))
    try:
        yield metric
    finally:
        unregister_metric(TOY)
        assert metric_registry.names() == metric_registry.KITTI


def test_the_kitti_metrics_are_registered_in_their_schema_order():
    assert metric_registry.names() == metric_registry.KITTI
    assert metric_registry.trackable() == ("t_rel", "r_rel", "ate", "t_rel_scale_aligned")
    assert [m.label for m in metric_registry.shown()] == [
        "t_rel %", "t_rel % (scale-aligned)", "scale fit", "r_rel deg/100m", "ATE m"
    ]  # fmt: skip
    assert metric_registry.get("ate").phrase(1.23456) == "ATE 1.235 m"
    assert metric_registry.get("t_rel").format(float("nan")) == "-"


def test_registering_refuses_what_would_break_a_table():
    compute = metric_registry.result_field("t_rel")
    for bad in ("Toy", "1toy", "toy-error", "toy error", ""):
        with pytest.raises(ValueError, match="lower-case letters"):
            Metric(name=bad, unit="m", compute=compute)
    with pytest.raises(ValueError, match="better='smaller', expected"):
        Metric(name="toy", unit="m", compute=compute, better="smaller")
    for name in ("segments", "split", "scale"):  # a column or JSON key that is not a metric
        with pytest.raises(ValueError, match="taken"):
            register_metric(Metric(name=name, unit="", compute=compute))
    with pytest.raises(ValueError, match="registered already"):
        register_metric(Metric(name="t_rel", unit="%", compute=compute), replace=True)
    with pytest.raises(ValueError, match="part of the schema"):
        unregister_metric("ate")
    with pytest.raises(KeyError, match="no metric"):
        unregister_metric("toy")
    assert metric_registry.names() == metric_registry.KITTI


def test_a_registered_metric_reaches_evaluate_poses(tmp_path, capsys, toy):
    gt = make_poses(400, seed=5)
    est = gt.copy()
    est[:, :3, 3] *= 0.9
    write_kitti_poses(tmp_path / "gt.txt", gt)
    write_kitti_poses(tmp_path / "est.txt", est)
    G, P = read_kitti_poses(tmp_path / "gt.txt"), read_kitti_poses(tmp_path / "est.txt")
    want = end_error(G, P, None)
    assert want > 1  # a tenth of the path short at the end
    args = ["poses", "--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt")]
    assert main(args) == 0
    head, _, row = capsys.readouterr().out.splitlines()[:3]
    assert "ATE m toy_end_error m segments" in " ".join(head.split())  # after the KITTI ones
    assert head.split()[-5:] == ["t_rel", "%", "(scale-aligned)", "scale", "fit"]  # view last
    assert f"{want:.3f}" in row.split()  # precise_digits: digits + 1
    assert main([*args, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)[TOY] == want  # the same float, not a rounding


def test_a_database_gains_the_column_and_keeps_opening_without_it(tmp_path, toy):
    path = tmp_path / "eval.sqlite"
    con = sqlite3.connect(path)  # version 2's scores table, as a service wrote it
    con.executescript(
        "CREATE TABLE scores (run TEXT NOT NULL, epoch INTEGER NOT NULL, sha256 TEXT NOT NULL,"
        " sequence TEXT NOT NULL, t_rel REAL, r_rel REAL, ate REAL, segments INTEGER, metrics "
        "TEXT, time REAL, t_rel_scale_aligned REAL, scale_fit REAL, split TEXT NOT NULL "
        "DEFAULT 'validation', PRIMARY KEY (run, epoch, sha256, sequence));"
        "INSERT INTO scores VALUES ('run', 0, 'aa', 'v', 7.5, 3.0, 1.2, 4, '{}', 5.0, 2.0, 1.1,"
        " 'validation'); PRAGMA user_version = 2;"
    )
    con.commit()
    con.close()
    db = EvalDB(path)
    (old,) = db.scores("run")
    assert old["t_rel"] == 7.5 and old[TOY] is None  # scored before the metric existed
    db.record("run", 1, "bb", [{"sequence": "v", "t_rel": 9.0, TOY: 0.25}])
    assert [r[TOY] for r in db.scores("run")] == [None, 0.25]
    db.close()
    unregister_metric(TOY)
    try:
        db = EvalDB(path)  # a process without the metric: the column is there, unread
        assert TOY not in db.scores("run")[1] and len(db.scores("run")) == 2
        db.close()
    finally:
        register_metric(toy)


class _Checkpoint:
    """What Ray Train hands ``validate_checkpoint``: ``path`` and ``as_directory()``."""

    def __init__(self, path):
        self.path = str(path)

    @contextlib.contextmanager
    def as_directory(self):
        yield self.path


def test_a_registered_metric_is_scored_stored_reported_and_tracked(tmp_path, capsys, toy):
    from deploy.evaluate.nightly import EXIT_REGRESSION, run_nightly
    from deploy.evaluate.service import serve, validate_checkpoint
    from trainer import checkpoint as ckpt
    from trainer.loop import LocalContext, run

    store = make_store(tmp_path / "store", {"a": 40, "b": 40, "v": 130}, width=72, height=72)
    rundir = tmp_path / "run"
    run(tiny_config(store, rundir, "epochs=1"), LocalContext(rundir), log=lambda s: None)
    # The eval service scores it, stores it, and prints it after t_rel.
    said = []
    assert serve(rundir, tmp_path / "eval.sqlite", once=True, log=said.append).scored == [0]
    db = EvalDB(tmp_path / "eval.sqlite")
    (row,) = db.scores("run")
    (metrics_json,) = db.con.execute("SELECT metrics FROM scores").fetchone()
    db.close()
    value = row[TOY]
    assert value == json.loads(metrics_json)[TOY] > 0
    gt = ClipStore.open(store).poses("v")
    traj = read_kitti_poses(rundir / "eval" / "epoch_0000" / "v.txt")  # as written: rounded
    assert value == pytest.approx(end_error(gt, traj, None), rel=1e-5)
    assert any(f"  toy_end_error {value:.2f} m" in s for s in said)
    # During training (Ray Train's validation function): merged into the run's metrics.
    got = validate_checkpoint(
        _Checkpoint(rundir / "epoch_0000"), str(rundir), str(tmp_path / "v.sqlite"), str(store), ["v"]
    )  # fmt: skip
    assert got["val_toy_end_error"] == value and "val_ate" not in got
    # The report shows it in its tables.
    assert main(["report", str(rundir), "--db", str(tmp_path / "eval.sqlite")]) == 0
    capsys.readouterr()
    page = (rundir / "report" / "report.html").read_text()
    assert page.count("<th>ATE m</th><th>toy_end_error m</th>") == 2  # per epoch, baselines
    assert f"<td>{value:.2f}</td><td>{row['segments']}</td><td>kept</td>" in page  # its digits
    # Nightly tracks it: a first night, then a checkpoint that ends far off regresses.
    config = tmp_path / "nightly.toml"
    config.write_text(
        f'db = "{tmp_path / "eval.sqlite"}"\nout = "{tmp_path / "nightly"}"\n'
        f'metrics = ["{TOY}"]\n[[runs]]\nname = "tiny"\nrun_dir = "{rundir}"\n'
        f'[[stores]]\nname = "synthetic"\nstore = "{store}"\nsequences = ["v"]\n'
    )
    first = run_nightly(config, night="2000-01-01", log=lambda s: None)
    assert first.rows[0][TOY] == value and not first.regressions
    md = (tmp_path / "nightly" / "2000-01-01" / "summary.md").read_text()
    assert "| ATE m | toy_end_error m |" in md and f"| {value:.2f} |" in md
    state = ckpt.load(rundir / "epoch_0000")
    last = sorted(k for k in state["model"] if k.startswith("head.") and k.endswith("bias"))[-1]
    w = last.replace("bias", "weight")
    state["model"][w] = torch.zeros_like(state["model"][w])
    state["model"][last] = torch.tensor([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])  # 5 m a frame
    state["epoch"] = 1
    ckpt.save(rundir / "epoch_0001", state)
    assert main(["nightly", "--config", str(config)]) == EXIT_REGRESSION
    out, err = capsys.readouterr()
    assert "toy_end_error" in out.splitlines()[0] and out.splitlines()[0].endswith(" m")
    assert f"sequence v: {TOY} " in err and "worse than the previous night" in err
    db = EvalDB(tmp_path / "eval.sqlite")
    nights = db.nightly_rows()
    db.close()
    assert [r["epoch"] for r in nights] == [0, 1] and nights[1][TOY] > 1.05 * value


def test_a_metric_where_higher_is_better_regresses_downwards(toy):
    from deploy.evaluate.nightly import _worse

    up = Metric(name="toy_up", unit="", compute=end_error, better="higher")
    assert _worse(up, 0.90, 1.0, 0.05) and not _worse(up, 0.96, 1.0, 0.05)
    assert _worse(toy, 1.06, 1.0, 0.05) and not _worse(toy, 1.04, 1.0, 0.05)
