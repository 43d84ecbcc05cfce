"""``evaluate report``: the static HTML page of a run, its figures, and how Chromium renders it."""

import shutil
import subprocess

import pytest
from factories import make_store
from trainer_setup import tiny_config

from deploy.evaluate.cli import main
from deploy.evaluate.service import serve
from trainer.config import ConfigError
from trainer.loop import LocalContext, run

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    store = make_store(
        tmp / "store", {"a": 40, "b": 40, "v": 130, "t": 130}, width=72, height=72, moving=True
    )
    rundir = tmp / "run"
    cfg = tiny_config(store, rundir, "epochs=2", 'data.test_sequences=["t"]')
    run(cfg, LocalContext(rundir), log=lambda s: None)
    serve(rundir, tmp / "eval.sqlite", once=True, log=lambda s: None)
    assert main(["report", str(rundir), "--db", str(tmp / "eval.sqlite")]) == 0
    return rundir / "report"


def _rows(html_part: str) -> list[list[str]]:
    import re

    return [
        re.findall(r"<td>(.*?)</td>", tr) for tr in re.findall(r"<tr[^>]*>(.*?)</tr>", html_part)
    ]


def test_every_table_shows_the_scale_view(report):
    """Metric t_rel, scale-aligned t_rel and the fitted scale side by side, in each table."""
    from core.evaldb import EvalDB

    page = (report / "report.html").read_text()
    head = "<th>t_rel %</th><th>t_rel % (scale-aligned)</th><th>scale fit</th>"
    assert page.count(head) == 3  # validation per epoch, validation baselines, test
    assert "One camera cannot measure scale" in page
    val = page[
        page.index("Validation and generalisation test: KITTI metrics per epoch") : page.index(
            "<h2>Validation and generalisation baselines"
        )
    ]
    db = EvalDB(report.parent.parent / "eval.sqlite")
    scores = db.scores("run")
    db.close()
    got = [r for r in _rows(val) if r]
    assert len(got) == len(scores) == 2
    for cells, row in zip(got, scores, strict=True):
        assert cells[:6] == [str(row["epoch"]), "validation", "v", f"{row['t_rel']:.3f}",
                             f"{row['t_rel_scale_aligned']:.3f}", f"{row['scale_fit']:.3f}"]  # fmt: skip
    base = page[page.index("<h2>Validation and generalisation baselines") : page.index("<h2>Test")]
    zero = next(r for r in _rows(base) if r and r[0] == "zero motion")
    assert zero[4] == "-" and zero[3] == zero[2] != "-"  # no scale makes it move: t_rel as is
    cv = next(r for r in _rows(base) if r and r[0] == "constant velocity")
    assert float(cv[4]) > 0


def test_page_holds_metrics_baselines_and_figures(report):
    page = (report / "report.html").read_text()
    assert (
        "Validation and generalisation test: KITTI metrics per epoch" in page
        and "class='best'" in page
    )
    assert "selection uses validation only" in page
    for kind in ("zero motion", "constant velocity", "classical vo"):
        assert kind in page
    # The test split: the selected epoch scored on "t", apart from validation, labelled so.
    test = page[page.index("<h2>Test (the selected epoch; never used for selection)</h2>") :]
    assert "<td>PoseConvGRU</td><td>t</td>" in test and "<td>v</td>" not in test
    assert "<td>t</td>" not in page[: page.index("<h2>Test")]
    assert (report / "test" / "t.txt").is_file()
    for png in ("trajectory_validation_v.png", "errors_validation_v.png",
                "trajectory_test_t.png", "errors_test_t.png", "loss.png", "validation.png"):  # fmt: skip
        assert f"src='{png}'" in page
        assert (report / png).read_bytes()[:8] == PNG


def test_chromium_renders_the_page(report):
    browser = next((b for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None)  # fmt: skip
    if browser is None:
        pytest.skip("no Chromium on this machine (.ci/run installs Debian's chromium)")
    shot = report / "screenshot.png"
    subprocess.run(
        [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
         f"--screenshot={shot}", "--window-size=1100,1400", (report / "report.html").as_uri()],
        check=True, capture_output=True, timeout=120,
    )  # fmt: skip
    from PIL import Image

    img = Image.open(shot).convert("L")
    assert img.size == (1100, 1400)
    # The page drew something: tables and figures, not a blank or an error page's few pixels.
    import numpy as np

    dark = int((np.asarray(img) < 128).sum())
    assert dark > 0.01 * img.size[0] * img.size[1]


def test_the_generalisation_split_is_scored_labelled_and_never_selects(tmp_path):
    """data.generalisation_sequences (a world family never trained on) are scored every epoch
    beside validation, tagged in the database, labelled on the page, and ignored by selection."""
    from core.evaldb import EvalDB

    store = make_store(
        tmp_path / "store", {"a": 40, "b": 40, "v": 130, "g": 130}, width=72, height=72,
        moving=True,
    )  # fmt: skip
    rundir = tmp_path / "run"
    cfg = tiny_config(store, rundir, "epochs=2", 'data.generalisation_sequences=["g"]')
    run(cfg, LocalContext(rundir), log=lambda s: None)
    lines = []
    serve(rundir, tmp_path / "eval.sqlite", once=True, log=lines.append)
    assert any("g (generalisation) t_rel" in line for line in lines)
    db = EvalDB(tmp_path / "eval.sqlite")
    rows = db.scores("run")
    assert {(r["sequence"], r["split"]) for r in rows} == {
        ("v", "validation"),
        ("g", "generalisation"),
    }
    val = {r["epoch"]: r["t_rel"] for r in rows if r["split"] == "validation"}
    want = min(val, key=lambda e: (val[e], e))
    assert db.best_epoch("run") == (want, pytest.approx(val[want]))
    # Make the generalisation score of the other epoch far better: selection must not move.
    other = 1 - want
    db.con.execute("UPDATE scores SET t_rel = 0.001 WHERE sequence = 'g' AND epoch = ?", (other,))
    db.con.commit()
    assert db.best_epoch("run")[0] == want
    assert set(db.retention("run")[0].values()) == set(val.values())
    db.close()
    assert main(["report", str(rundir), "--db", str(tmp_path / "eval.sqlite")]) == 0
    page = (rundir / "report" / "report.html").read_text()
    per_epoch = [r for r in _rows(page) if r and r[1] == "generalisation test"]
    assert [r[2] for r in per_epoch] == ["g", "g"]
    assert any(r and r[1] == "g (generalisation test)" for r in _rows(page))  # its baselines
    with pytest.raises(ConfigError, match="generalisation sequence a shares frames with a; give"):
        tiny_config(store, rundir, 'data.generalisation_sequences=["a"]')
