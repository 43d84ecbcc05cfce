"""``evaluate report``: the static HTML page of a run, its figures, and how Chromium renders it."""

import shutil
import subprocess

import pytest
from factories import make_store
from trainer_setup import tiny_config

from deploy.evaluate.cli import main
from deploy.evaluate.service import serve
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


def test_page_holds_metrics_baselines_and_figures(report):
    page = (report / "report.html").read_text()
    assert "Validation: KITTI metrics per epoch" in page and "class='best'" in page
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
