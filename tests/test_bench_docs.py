"""scripts/bench_docs.py: the docs' benchmark figures come from the benches' summary lines.

The committed README.md paragraph and docs/benchmarks.md headline between the bench markers
must be exactly what the script writes from the committed bench/results/*.txt: a figure edited
by hand in either document (or a results file updated without `make bench-docs`) fails here.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


bd = _load("bench_docs", ROOT / "scripts" / "bench_docs.py")

TRAIN = """\
# command: python bench/train.py
# date: 2026-12-21 12:00 UTC
# machine: 2 CPUs (test), torch 2.13.0+cpu, 2 torch threads
bench: train_vs_bare_fp32 ratio=1.19 target=1.5 FAIL
bench: train_bf16_vs_fp32 ratio=1.31 target=2.0 FAIL
bench: train_data_wait ratio=0.022 target=0.05 pass
"""
INFER = """\
# command: python bench/infer.py --rounds 3
# date: 2026-12-21 13:00 UTC
# machine: 2 CPUs (test)
bench: infer_demo_eager ratio=0.91 target=0.80 pass
bench: infer_demo_onnx ratio=0.77 target=0.80 FAIL
bench: infer_something_new ratio=4.20 target=1.00 pass
"""


def _results(tmp_path: Path) -> Path:
    d = tmp_path / "results"
    d.mkdir()
    (d / "train.txt").write_text(TRAIN)
    (d / "infer.txt").write_text(INFER)
    return d


def _copies(tmp_path: Path) -> dict[Path, object]:
    """tmp copies of the real README.md and docs/benchmarks.md, with their region writers."""
    out = {}
    for src, make in bd.REGIONS.items():
        dst = tmp_path / src.name
        dst.write_text(src.read_text())
        out[dst] = make
    return out


def _outside(text: str) -> tuple[str, str]:
    """The text before the begin marker (included) and after the end marker (included)."""
    a = text.index(bd.BEGIN) + len(bd.BEGIN)
    b = text.index(bd.END)
    return text[:a], text[b:]


def _inside(text: str) -> str:
    return text[text.index(bd.BEGIN) + len(bd.BEGIN) : text.index(bd.END)]


def _words(text: str) -> str:
    """``text`` with its line breaks as spaces (the paragraph is wrapped at 100 columns)."""
    return " ".join(text.split())


def test_rewrite_replaces_the_region_and_keeps_the_rest(tmp_path):
    files = _copies(tmp_path)
    before = {p: p.read_text() for p in files}
    new = bd.render(bd.load_results(_results(tmp_path)), files)
    readme, bench = (new[p] for p in files)
    for path, text in new.items():
        assert _outside(text) == _outside(before[path]), f"{path.name}: prose outside changed"
        assert _inside(text) != _inside(before[path])
    inside = _words(_inside(readme))
    assert "the trainer at 1.19x a bare fp32 step of the same network (target >= 1.5, FAIL)" in (
        inside
    )
    assert "2.2 % of the trainer's time waiting for data (target < 5.0 %, pass)" in inside
    assert "ONNX Runtime 0.77 (target >= 0.80, FAIL)" in inside
    assert "`infer_something_new` 4.20 (target 1.00, pass)" in inside  # no phrase: named as is
    # a bench without a results file is left out, not invented
    assert "store" not in inside.split("[docs/benchmarks.md]")[1]
    table = _inside(bench)
    assert "| `bench/infer.py` | `infer_demo_onnx` | 0.77 | >= 0.80 | **FAIL** |" in table
    assert "| `bench/train.py` | `train_data_wait` | 0.022 | < 0.05 | pass |" in table
    assert "`python bench/infer.py --rounds 3`, 2026-12-21 13:00 UTC, 2 CPUs (test)" in _words(
        table
    )
    # written twice, the same text: the region is the whole of what is generated
    for path, text in new.items():
        path.write_text(text)
    assert bd.render(bd.load_results(tmp_path / "results"), files) == new


def test_a_figure_edited_by_hand_differs_from_what_the_script_writes(tmp_path):
    files = _copies(tmp_path)
    results = bd.load_results(_results(tmp_path))
    readme = next(iter(files))
    readme.write_text(bd.render(results, files)[readme])
    edited = readme.read_text().replace("1.19x", "1.91x")
    assert edited != readme.read_text()
    readme.write_text(edited)
    assert bd.render(results, files)[readme] != readme.read_text()
    assert "1.19x" in bd.render(results, files)[readme]


def test_committed_docs_are_what_the_committed_results_give():
    results = bd.load_results()
    assert set(results) == set(bd.HEADLINE), (
        f"bench/results/ lacks {sorted(set(bd.HEADLINE) - set(results))}: run the bench, then "
        "`make bench-docs`"
    )
    for path, text in bd.render(results).items():
        assert path.read_text() == text, (
            f"{path.relative_to(ROOT)}: the figures between {bd.BEGIN} and {bd.END} are not what "
            "bench/results/ gives; run `make bench-docs` (never edit them by hand)"
        )


def test_check_cli_passes_on_the_committed_tree():
    proc = subprocess.run(
        [sys.executable, "scripts/bench_docs.py", "--check"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr


def test_missing_markers_are_one_named_error(tmp_path):
    doc = tmp_path / "README.md"
    doc.write_text("# Title\n\nno markers here\n")
    with pytest.raises(bd.BenchDocsError, match=r"README\.md: needs exactly one .*found 0 begin"):
        bd.render({}, {doc: bd.readme_region})
    doc.write_text(f"{bd.END}\n{bd.BEGIN}\n")
    with pytest.raises(bd.BenchDocsError, match="found 1 begin, 1 end"):
        bd.render({}, {doc: bd.readme_region})


def test_a_line_that_is_no_summary_line_names_file_and_line(tmp_path):
    d = _results(tmp_path)
    (d / "infer.txt").write_text(INFER + "bench: infer_demo_eager ratio=0.9\n")
    with pytest.raises(bd.BenchDocsError, match=r"infer\.txt:7: not a summary line"):
        bd.load_results(d)


def test_bench_save_summary_writes_what_the_script_reads(tmp_path, monkeypatch):
    common = _load("bench_common_for_test", ROOT / "bench" / "common.py")
    monkeypatch.setattr(common, "SUMMARY_DIR", tmp_path / "summary")
    monkeypatch.setattr(sys, "argv", [str(ROOT / "bench" / "infer.py"), "--rounds", "3"])
    lines = [
        "bench: infer_demo_eager ratio=0.91 target=0.80 pass",
        "bench: infer_demo_onnx ratio=0.77 target=0.80 FAIL",
    ]
    path = common.save_summary("infer", lines)
    assert path == tmp_path / "summary" / "infer.txt"
    s = bd.parse_summary(path.read_text(), "infer", str(path))
    assert [(x.name, x.ratio, x.target, x.ok) for x in s.lines] == [
        ("infer_demo_eager", "0.91", "0.80", True),
        ("infer_demo_onnx", "0.77", "0.80", False),
    ]
    assert s.header["command"] == "python bench/infer.py --rounds 3"
    assert s.header["date"].endswith(" UTC") and "CPUs" in s.header["machine"]


def test_collect_copies_full_runs_only(tmp_path):
    saved, results = tmp_path / "saved", tmp_path / "results"
    saved.mkdir()
    (saved / "infer.txt").write_text(INFER)
    (saved / "infer_rss.txt").write_text(INFER)  # a partial run: not the headline's
    assert bd.collect(saved, results) == ["infer"]
    assert sorted(p.name for p in results.iterdir()) == ["infer.txt"]
