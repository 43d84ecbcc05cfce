"""Write the benchmark figures of README.md and docs/benchmarks.md from the benches' own lines.

Every bench ends with its summary lines, one per target (``bench: NAME ratio=R target=T
pass|FAIL``), and saves them with the command, date and machine of the run to
``bench-out/summary/BENCH.txt`` (``bench/common.py``, ``save_summary``). This script:

1. copies the saved files of full runs (the :data:`HEADLINE` benches) over ``bench/results/``,
   the committed record (``--no-collect``: skip; a bench not run since keeps its file);
2. rewrites, from ``bench/results/*.txt`` alone, the region between :data:`BEGIN` and
   :data:`END` in README.md (one paragraph) and in docs/benchmarks.md (the headline table and
   where each figure was measured). Everything outside the markers is left as it is.

``--check`` writes nothing and exits 1 naming each file whose region is not what the results
give (``tests/test_bench_docs.py`` runs the same comparison, so a figure edited by hand in
the docs fails the tests). ``make bench-docs`` runs this after the benches (``make bench``).

    python scripts/bench_docs.py [--no-collect] [--check]
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
SAVED = ROOT / "bench-out" / "summary"
README = ROOT / "README.md"
BENCHMARKS = ROOT / "docs" / "benchmarks.md"
BEGIN = "<!-- bench:begin -->"
END = "<!-- bench:end -->"

HEADLINE = ("train", "infer", "store", "ingest_speed", "metrics", "synth", "synth_worlds")
"""The benches whose full runs make the headline, in the order the docs list them (a partial
run saves under another name, e.g. ``infer_rss``, and stays out of it)."""

LINE = re.compile(
    r"^bench: (?P<name>[A-Za-z0-9_.-]+) ratio=(?P<ratio>\S+) target=(?P<target>\S+) "
    r"(?P<verdict>pass|FAIL)$"
)


class BenchDocsError(Exception):
    """A results file or a document this script cannot use (the message names it)."""


@dataclass(frozen=True)
class Line:
    name: str
    ratio: str
    target: str
    ok: bool

    @property
    def verdict(self) -> str:
        return "pass" if self.ok else "FAIL"


@dataclass
class Summary:
    """One bench's saved summary: its header (``# key: value``) and its lines."""

    bench: str
    header: dict[str, str] = field(default_factory=dict)
    lines: list[Line] = field(default_factory=list)


def parse_summary(text: str, bench: str, where: str) -> Summary:
    """The summary of ``bench`` from a saved file's ``text`` (``where`` names it in errors)."""
    out = Summary(bench)
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            key, sep, value = line[1:].partition(":")
            if sep:
                out.header[key.strip()] = value.strip()
            continue
        m = LINE.match(line)
        if not m:
            raise BenchDocsError(
                f"{where}:{lineno}: not a summary line ('bench: NAME ratio=R target=T "
                f"pass|FAIL'): {line!r}; rerun the bench or fix the file"
            )
        out.lines.append(Line(m["name"], m["ratio"], m["target"], m["verdict"] == "pass"))
    if not out.lines:
        raise BenchDocsError(f"{where}: no summary line; rerun the bench")
    return out


def load_results(results: Path = RESULTS) -> dict[str, Summary]:
    """The :data:`HEADLINE` benches' summaries in ``results`` (a bench without a file is left
    out), in headline order."""
    out = {}
    for bench in HEADLINE:
        path = results / f"{bench}.txt"
        if path.is_file():
            out[bench] = parse_summary(path.read_text(), bench, str(path))
    return out


def collect(saved: Path = SAVED, results: Path = RESULTS) -> list[str]:
    """Copy the headline benches' saved summaries from ``saved`` over ``results`` (each is
    parsed first: a broken file is an error, not a record); the benches copied."""
    copied = []
    for bench in HEADLINE:
        src = saved / f"{bench}.txt"
        if src.is_file():
            parse_summary(src.read_text(), bench, str(src))
            results.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, results / src.name)
            copied.append(bench)
    return copied


# ------------------------------------------------------------------------------------------
# What each line says, in words. A line not listed here is written as its name and ratio.

# name: (phrase with {ratio} / {pct}, comparison of the target, target shown as a percentage)
PHRASES: dict[str, tuple[str, str, bool]] = {
    "train_vs_bare_fp32": (
        "the trainer at {ratio}x a bare fp32 step of the same network",
        ">=",
        False,
    ),
    "train_bf16_vs_fp32": ("a bare bf16 + channels-last step at {ratio}x fp32", ">=", False),
    "train_data_wait": ("{pct} % of the trainer's time waiting for data", "<", True),
    "infer_demo_eager": ("at the demo's size eager PyTorch {ratio}", ">=", False),
    "infer_demo_torchscript": ("TorchScript {ratio}", ">=", False),
    "infer_demo_onnx": ("ONNX Runtime {ratio}", ">=", False),
    "infer_paper_eager": ("at the paper's size (12 frames) eager {ratio}", ">=", False),
    "infer_paper_torchscript": ("TorchScript {ratio}", ">=", False),
    "infer_paper_onnx": ("ONNX Runtime {ratio}", ">=", False),
    "infer_rss_3x_log": ("peak memory {ratio}x over a 3x longer log", "<=", False),
    "store_read": ("`ClipDataset` at {ratio}x a bare pyarrow + OpenCV loop", ">=", False),
    "store_row_checks": ("row checks keep {ratio} of the reader's speed", ">=", False),
    "store_rss_3x": ("peak memory {ratio}x over 3x the data", "<=", False),
    "store_s3_fetch": ("from S3 {ratio}x the bytes needed", "<=", False),
    "ingest_kitti_jpeg_1w_vs_bare": ("KITTI PNG -> JPEG at {ratio}x a bare loop", ">=", False),
    "ingest_kitti_jpeg_2w_vs_1w": ("{ratio}x that with two workers", ">=", False),
    "ingest_mcap_jpeg_to_png_re-encode_1w_vs_bare": (
        "MCAP JPEG -> PNG at {ratio}x a bare loop",
        ">=",
        False,
    ),
    "ingest_mcap_jpeg_to_png_re-encode_2w_vs_1w": ("{ratio}x that with two workers", ">=", False),
    "metrics": ("{ratio}x the devkit's per-segment loop, same values required", ">=", False),
    "synth_output_identical": ("output identical to the baseline's: {yes}", ">=", False),
    "synth_stage_speedup": ("the demo's render stage at {ratio}x the baseline's", ">=", False),
    "synth_frame_speedup": ("{ratio}x per frame", ">=", False),
    "synth_world_cost": ("a randomised world's frame at {ratio}x a classic one's", "<=", False),
}

WIDTH = 100  # the documents' hand-wrapped line length

WHAT = {
    "train": "training (`bench/train.py`)",
    "infer": "`deploy infer`, the whole call over a 2100-frame log as a share of the bare "
    "network's speed (`bench/infer.py`)",
    "store": "clip reading (`bench/store.py`, 640x192)",
    "ingest_speed": "ingest (`bench/ingest_speed.py`, one worker)",
    "metrics": "the KITTI metric (`bench/metrics.py`)",
    "synth": "rendering, the classic world on both sides against 891c78b (`bench/synth.py`)",
    "synth_worlds": "the world families (`bench/synth_worlds.py`)",
}


def _pct(value: str) -> str:
    try:
        return f"{float(value) * 100:.1f}"
    except ValueError:
        return value


def _phrase(line: Line) -> str:
    """``line`` in words with its target and verdict: ``... 0.90 (target >= 0.80, pass)``."""
    if line.name not in PHRASES:
        return f"`{line.name}` {line.ratio} (target {line.target}, {line.verdict})"
    text, cmp, as_pct = PHRASES[line.name]
    words = text.format(ratio=line.ratio, pct=_pct(line.ratio), yes="yes" if line.ok else "no")
    target = f"{_pct(line.target)} %" if as_pct else line.target
    if line.name == "synth_output_identical":
        return f"{words} ({line.verdict})"
    return f"{words} (target{NBSP}{cmp}{NBSP}{target}, {line.verdict})"


def readme_region(results: dict[str, Summary]) -> str:
    """README.md's benchmark paragraph: every headline line in words."""
    parts = [
        f"{WHAT.get(s.bench, s.bench)}: " + ", ".join(_phrase(line) for line in s.lines)
        for s in results.values()
    ]
    head = (
        "Benchmark figures: each bench's last summary lines (`bench/results/`, written here by "
        "`make bench-docs`; what each compares, the machine and the history in "
        "[docs/benchmarks.md](docs/benchmarks.md)): "
    )
    return _wrap(head + ("; ".join(parts) if parts else "none saved yet") + ".")


NBSP = "\u00a0"
"""Joins "target >= 0.80" while wrapping (textwrap breaks at ASCII spaces only): a line that
began with ">" would render as a quote."""


def _wrap(text: str, indent: str = "") -> str:
    text = text.replace(" -> ", f"{NBSP}->{NBSP}")
    out = textwrap.fill(
        text, WIDTH, subsequent_indent=indent, break_long_words=False, break_on_hyphens=False
    )
    return out.replace(NBSP, " ")


def _md(text: str) -> str:
    return text.replace("|", "\\|")


def benchmarks_region(results: dict[str, Summary]) -> str:
    """docs/benchmarks.md's headline: one table row a summary line, then each bench's run."""
    rows = ["| bench | summary line | measured | target | result |", "|---|---|---|---|---|"]
    runs = []
    for s in results.values():
        for line in s.lines:
            cmp = PHRASES.get(line.name, ("", "vs", False))[1]
            rows.append(
                f"| `bench/{s.bench}.py` | `{line.name}` | {line.ratio} | {cmp} {line.target} "
                f"| {'pass' if line.ok else '**FAIL**'} |"
            )
        h = s.header
        run = f"- `bench/{s.bench}.py`: `{_md(h.get('command', '?'))}`, {h.get('date', '?')}"
        run += f", {h.get('machine', '?')}"
        if h.get("source"):
            run += f"; {h['source']}"
        runs.append(_wrap(run + ".", "  "))
    if not results:
        return "No bench has saved its summary lines yet (`make bench`, then `make bench-docs`)."
    return "\n".join(
        [
            _wrap(
                "Written by `make bench-docs` (`scripts/bench_docs.py`) from "
                "`bench/results/*.txt`, the summary lines each bench saved "
                "(`tests/test_bench_docs.py` fails when this table and those files disagree: "
                "change the files by rerunning the bench, never the table). The sections below "
                "say what each figure compares and why it stands where it does."
            ),
            "",
            *rows,
            "",
            "Where and how each was measured:",
            "",
            *runs,
        ]
    )


REGIONS = {README: readme_region, BENCHMARKS: benchmarks_region}


def replace_region(text: str, body: str, where: str) -> str:
    """``text`` with what lies between its one :data:`BEGIN` and :data:`END` marker lines
    replaced by ``body`` (the markers and everything outside them kept byte for byte)."""
    begins = [m.start() for m in re.finditer(re.escape(BEGIN), text)]
    ends = [m.start() for m in re.finditer(re.escape(END), text)]
    if len(begins) != 1 or len(ends) != 1 or ends[0] < begins[0]:
        raise BenchDocsError(
            f"{where}: needs exactly one '{BEGIN}' line followed by one '{END}' line around "
            f"the generated figures (found {len(begins)} begin, {len(ends)} end); restore them"
        )
    head = text[: begins[0] + len(BEGIN)]
    return head + "\n" + body.rstrip("\n") + "\n" + text[ends[0] :]


def render(results: dict[str, Summary], files: dict[Path, object] | None = None) -> dict:
    """{path: the file's text with its region written from ``results``} for ``files``
    (default :data:`REGIONS`: README.md and docs/benchmarks.md)."""
    out = {}
    for path, make in (files or REGIONS).items():
        out[path] = replace_region(path.read_text(), make(results), str(path))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--no-collect", action="store_true", help="do not copy bench-out/summary/")
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 if stale")
    a = p.parse_args(argv)
    try:
        if not a.check and not a.no_collect:
            copied = collect()
            print(f"bench_docs: copied {', '.join(copied) or 'nothing'} from {SAVED}")
        new = render(load_results())
    except BenchDocsError as exc:
        print(f"bench_docs: {exc}", file=sys.stderr)
        return 1
    stale = [path for path, text in new.items() if path.read_text() != text]
    if a.check:
        for path in stale:
            print(
                f"bench_docs: {path.relative_to(ROOT)}: the figures between the bench markers "
                "are not what bench/results/ says; run `make bench-docs`",
                file=sys.stderr,
            )
        return 1 if stale else 0
    for path in stale:
        path.write_text(new[path])
        print(f"bench_docs: wrote {path.relative_to(ROOT)}")
    if not stale:
        print("bench_docs: README.md and docs/benchmarks.md already match bench/results/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
