"""``evaluate nightly``: two nights end to end; the second sees the first; a regression fails."""

import math

import torch
from factories import make_store
from trainer_setup import tiny_config

from deploy.evaluate.cli import main
from deploy.evaluate.nightly import EXIT_REGRESSION, run_nightly
from trainer import checkpoint as ckpt
from trainer.loop import LocalContext, run


def test_two_nights_and_a_regression(tmp_path, capsys):
    store = make_store(tmp_path / "store", {"a": 40, "b": 40, "v": 130}, width=72, height=72)
    rundir = tmp_path / "run"
    run(tiny_config(store, rundir, "epochs=1"), LocalContext(rundir), log=lambda s: None)
    config = tmp_path / "nightly.toml"
    config.write_text(
        f'db = "{tmp_path / "eval.sqlite"}"\nout = "{tmp_path / "nightly"}"\nthreshold = 0.05\n'
        f'[[runs]]\nname = "tiny"\nrun_dir = "{rundir}"\n'
        f'[[stores]]\nname = "synthetic"\nstore = "{store}"\nsequences = ["v"]\n'
    )
    assert main(["nightly", "--config", str(config)]) == 0
    out = capsys.readouterr().out
    assert "no earlier night" in out and "scale-aligned" in out and "scale fit x" in out
    second = run_nightly(config, log=lambda s: None)
    assert second.compared_with is not None and not second.regressions  # same checkpoint
    md = (tmp_path / "nightly" / second.night / "summary.md").read_text()
    assert "| t_rel % | t_rel % (scale-aligned) | scale fit |" in md
    (row,) = second.rows
    assert 0 < row["t_rel_scale_aligned"] < math.inf and 0 < row["scale_fit"] < math.inf  # it moves
    assert f"{row['t_rel_scale_aligned']:.3f} | {row['scale_fit']:.3f}" in md
    page = (tmp_path / "nightly" / second.night / "tiny" / "report" / "report.html").read_text()
    assert (
        "constant velocity" in page and "trajectory_validation_v.png" in page
    )  # baselines, figures
    # A worse checkpoint appears: the model now claims 5 m forward per frame.
    state = ckpt.load(rundir / "epoch_0000")
    last = sorted(k for k in state["model"] if k.startswith("head.") and k.endswith("bias"))[-1]
    w = last.replace("bias", "weight")
    state["model"][w] = torch.zeros_like(state["model"][w])
    state["model"][last] = torch.tensor([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])
    state["epoch"] = 1
    ckpt.save(rundir / "epoch_0001", state)
    assert main(["nightly", "--config", str(config)]) == EXIT_REGRESSION
    err = capsys.readouterr().err
    assert "run tiny (epoch 1)" in err and "sequence v" in err and "t_rel" in err
    assert "previous night" in err


def test_shipped_schedules_are_well_formed():
    from pathlib import Path

    import yaml

    from deploy.evaluate.nightly import NightlyConfig

    d = Path(__file__).resolve().parents[1] / "deploy" / "nightly"
    NightlyConfig.load(d / "nightly.toml")
    service = (d / "poseconvgru-nightly.service").read_text()
    assert "ExecStart=" in service and "evaluate nightly --config" in service
    assert "OnCalendar=" in (d / "poseconvgru-nightly.timer").read_text()
    (line,) = [x for x in (d / "crontab").read_text().splitlines() if x and not x.startswith("#")]
    assert len(line.split()[:5]) == 5 and "evaluate nightly --config" in line
    docs = list(yaml.safe_load_all((d / "k8s-cronjob.yaml").read_text()))
    kinds = [x["kind"] for x in docs]
    assert "CronJob" in kinds and "ConfigMap" in kinds
    rayjob = yaml.safe_load(
        next(x for x in docs if x["kind"] == "ConfigMap")["data"]["rayjob.yaml"]
    )
    assert rayjob["kind"] == "RayJob" and "evaluate nightly" in rayjob["spec"]["entrypoint"]


def test_a_misspelt_nightly_key_is_named_with_its_likely_meaning(tmp_path):
    import pytest

    from deploy.evaluate.nightly import NightlyConfig, NightlyConfigError

    base = 'db = "e.sqlite"\nout = "o"\n[[runs]]\nname = "a"\nrun_dir = "r"\n'
    base += '[[stores]]\nname = "s"\nstore = "st"\n'
    cases = {
        "treshold = 0.05\n": r"unknown key\(s\): 'treshold' \(did you mean 'threshold'\?\)",
        "threshold = -1\n": "threshold must be a number > 0",
        "threshold = true\n": "threshold must be a number > 0",
    }
    for extra, message in cases.items():
        (tmp_path / "n.toml").write_text(extra + base)
        with pytest.raises(NightlyConfigError, match=message):
            NightlyConfig.load(tmp_path / "n.toml")
    (tmp_path / "n.toml").write_text(base.replace("store = ", "stor = "))
    with pytest.raises(NightlyConfigError, match=r"in stores\[0\]: 'stor' \(did you mean 'store'"):
        NightlyConfig.load(tmp_path / "n.toml")
    (tmp_path / "n.toml").write_text(base)
    assert NightlyConfig.load(tmp_path / "n.toml").threshold == 0.05


def test_an_old_nightly_table_gains_the_scale_columns(tmp_path):
    """A database whose ``nightly`` table predates the scale view (nightly.py created it on its
    own then): opening it migrates the table once (schema version 3), old rows keep NULL."""
    import sqlite3

    from core import evaldb
    from core.evaldb import EvalDB, columns

    path = tmp_path / "eval.sqlite"
    con = sqlite3.connect(path)
    con.executescript(
        "CREATE TABLE nightly (night TEXT NOT NULL, run TEXT NOT NULL, epoch INTEGER NOT NULL, "
        "sha256 TEXT NOT NULL, store TEXT NOT NULL, sequence TEXT NOT NULL, t_rel REAL, "
        "r_rel REAL, ate REAL, segments INTEGER, time REAL, "
        "PRIMARY KEY (night, run, store, sequence));"
        "INSERT INTO nightly VALUES ('n1', 'r', 0, 'aa', 's', 'v', 5.0, 1.0, 2.0, 3, 0.0);"
    )
    con.commit()
    con.close()
    db = EvalDB(path)
    db.close()
    db = EvalDB(path)  # a second night: nothing more to add
    assert evaldb.migrate(db.con) == evaldb.SCHEMA_VERSION
    assert columns(db.con, "nightly")[-2:] == ["t_rel_scale_aligned", "scale_fit"]
    (row,) = db.nightly_rows()
    assert (row["t_rel"], row["t_rel_scale_aligned"], row["scale_fit"]) == (5.0, None, None)
    assert db.previous_night("n2") == "n1" and db.previous_night("n1") is None
    assert db.night_value("n1", "r", "s", "v", "ate") == 2.0
    db.record_night([{**row, "night": "n2", "t_rel": 4.0, "scale_fit": 1.5}])
    assert db.best_night_value("r", "s", "v", "t_rel") == 4.0
    assert [r["scale_fit"] for r in db.nightly_rows()] == [None, 1.5]
    db.close()


def test_nightly_reaches_the_database_through_evaldb_only():
    """No SQL of its own beside ``core/evaldb.py`` (it had an INSERT twin of ``record``)."""
    from pathlib import Path

    src = (Path(__file__).resolve().parents[1] / "deploy" / "evaluate" / "nightly.py").read_text()
    assert ".con" not in src and "INSERT" not in src and "SELECT" not in src
