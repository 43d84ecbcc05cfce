"""``evaluate report RUN_DIR``: a static HTML page of a run, with the paper's figures as PNG.

``OUT/report.html`` (no server needed; open the file) holds:

* validation: the metrics per epoch and sequence from the eval database (every registered one,
  ``core.metric_registry``: the KITTI numbers and any beyond them), the best epoch
  (selected on validation only, on the metric-scale t_rel) marked, and which epochs'
  checkpoints are still on disk;
* everywhere a t_rel is shown, the scale view beside it: t_rel after the least-squares scale
  alignment and the fitted scale (gt / est), so a reader tells an error of scale (the two
  t_rel far apart, the fit far from 1) from one of shape (both large);
* test: the selected epoch scored here on the run's ``data.test_sequences`` (never used to
  choose anything), labelled as test;
* the same metrics for the baselines (zero motion, constant velocity, classical mono VO) on the
  same sequences, so a number means something;
* per sequence: the trajectory in the x-z plane (ground truth, the best epoch, the baselines),
  translation and rotation error vs path length, and vs speed;
* the training and validation loss curves (from metrics.jsonl).
"""

from __future__ import annotations

import html
import shutil
import tempfile
from pathlib import Path

import numpy as np

from core import metric_registry, metrics
from core.errors import ClipRangeError, StoreError
from core.evaldb import EvalDB
from core.store import ClipStore
from core.store.slices import file_stem
from core.trajectory_io import read_kitti_poses
from deploy.evaluate.baselines import BASELINES, baseline_trajectory
from trainer import checkpoint as ckpt
from trainer.config import config_from_dict
from trainer.runlog import read_records

LABELS = {"validation": "validation", "generalisation": "generalisation test"}
"""How the page names each split the eval service scores: generalisation sequences are a world
family training never drew from, scored every epoch and never used to select."""

COLOURS = {"ground truth": "black", "model": "tab:red", "zero_motion": "tab:gray",
           "constant_velocity": "tab:blue", "classical_vo": "tab:green"}  # fmt: skip


def _plt():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def write_report(
    run_dir: str | Path,
    db_path: str | Path,
    store: str | None = None,
    sequences: list[str] | None = None,
    out: str | Path | None = None,
) -> Path:
    """Write OUT/report.html (default RUN_DIR/report/) and its PNGs; returns the HTML path.

    ``run_dir`` may be a ``pyarrow.fs`` URI: the files the report reads (metrics.jsonl, the
    best epoch's trajectories) are fetched into a temporary folder, and ``out`` defaults to
    ``./report-RUN`` (a local folder: the report is for a browser)."""
    remote = ckpt.is_uri(run_dir)
    local = Path(tempfile.mkdtemp(prefix="report-")) if remote else Path(run_dir)
    out = Path(out or (Path(f"report-{ckpt.name(run_dir)}") if remote else local / "report"))
    run = ckpt.name(run_dir)
    # The state files first: a damaged database or log is refused before anything is written.
    db = EvalDB(db_path)
    try:
        rows = db.scores(run)
        best = db.best_epoch(run)
    finally:
        db.close()
    history = _history(run_dir, local, remote)
    out.mkdir(parents=True, exist_ok=True)
    newest = ckpt.newest_valid(run_dir, log=lambda s: None)
    if newest is None:
        raise ckpt.CheckpointError(f"{run_dir}: no valid checkpoint to report on")
    cfg = config_from_dict(newest[1]["config"])
    store_uri = store or cfg.data.store
    seqs = sequences or sorted({r["sequence"] for r in rows}) or cfg.data.val_sequences
    held = set(cfg.data.generalisation_sequences) | {
        r["sequence"] for r in rows if r.get("split") == "generalisation"
    }
    st = ClipStore.open(store_uri)
    on_disk = {int(ckpt.NAME.match(ckpt.name(d)).group(1)) for d in ckpt.listed(run_dir)}
    if best is not None and best[0] not in on_disk:
        best = None  # scored, then deleted by hand: name no checkpoint that is not there
    figures: dict[str, list[str]] = {}
    baseline_rows = []
    for name in seqs:
        gt = st.poses(name)
        if not np.isfinite(gt).all():
            continue
        model = None
        if best is not None:
            rel = ("eval", ckpt.dir_name(best[0]), f"{file_stem(name)}.txt")
            p = local.joinpath(*rel)
            if remote:
                p.parent.mkdir(parents=True, exist_ok=True)
                ckpt.download(ckpt.join(run_dir, *rel), p)
            if p.is_file():
                model = read_kitti_poses(p)
        split = "generalisation" if name in held else "validation"
        baseline_rows += [
            (kind, f"{seq} ({LABELS[split]})" if split != "validation" else seq, r)
            for kind, seq, r in _figures(out, split, name, st, gt, model, cfg, figures)
        ]
    # Test: the epoch chosen on validation, scored on the test split here and now.
    test_rows = []
    tests = [t for t in cfg.data.test_sequences if _in_store(st, t)]
    test_missing = [t for t in cfg.data.test_sequences if t not in tests]
    if best is not None and tests:
        from deploy.evaluate.checkpoint import evaluate_checkpoint

        scored = evaluate_checkpoint(
            ckpt.join(run_dir, ckpt.dir_name(best[0])), store_uri, tests, out / "test"
        )
        for sc in scored:
            if sc.result is None:
                continue
            test_rows.append(("PoseConvGRU", sc.sequence, sc.result))
            model = read_kitti_poses(sc.path)
            test_rows += _figures(
                out, "test", sc.sequence, st, st.poses(sc.sequence), model, cfg, figures
            )
    curves = _loss_png(out / "loss.png", history)
    val_curve = _validation_png(out / "validation.png", rows)
    page = _html(
        run, rows, best, baseline_rows, figures, curves, on_disk, test_rows, test_missing, val_curve
    )
    path = out / "report.html"
    path.write_text(page, encoding="utf-8")
    if remote:
        shutil.rmtree(local, ignore_errors=True)
    return path


def _in_store(st: ClipStore, name: str) -> bool:
    try:
        return st.has_poses(name)
    except (ClipRangeError, StoreError):
        return False


def _figures(out: Path, split: str, name: str, st, gt, model, cfg, figures) -> list:
    """The baselines' scores on one sequence, and its trajectory and error figures (the
    model's, where ``model`` is a trajectory) in ``figures["split name"]``."""
    trajs = {"ground truth": gt}
    if model is not None:
        trajs["model"] = model
    results, rows = {}, []
    for kind in BASELINES:
        trajs[kind] = baseline_trajectory(kind, st, name, cfg.data.train_sequences)
        results[kind] = metrics.kitti_metrics(gt, trajs[kind])
        rows.append((kind, name, results[kind]))
    if model is not None:
        results["model"] = metrics.kitti_metrics(gt, model)
    stem = f"{split}_{file_stem(name)}"
    figures[f"{split} {name}"] = [
        _trajectory_png(out / f"trajectory_{stem}.png", name, trajs),
        _errors_png(out / f"errors_{stem}.png", name, results),
    ]
    return rows


def _trajectory_png(path: Path, name: str, trajs: dict[str, np.ndarray]) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 6))
    for label, T in trajs.items():
        ax.plot(T[:, 0, 3], T[:, 2, 3], label=label.replace("_", " "), color=COLOURS[label],
                lw=2 if label in ("ground truth", "model") else 1)  # fmt: skip
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(f"sequence {name}: trajectory (x-z)")
    ax.axis("equal")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path.name


def _errors_png(path: Path, name: str, results: dict[str, metrics.KittiResult]) -> str:
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for label, r in results.items():
        for col, (table, xlabel) in enumerate(
            ((r.by_length, "path length (m)"), (r.by_speed, "speed (m/s)"))
        ):
            if not table:
                continue
            xs = sorted(table)
            axes[0, col].plot(xs, [table[x][0] for x in xs], "o-", label=label.replace("_", " "), color=COLOURS[label])  # fmt: skip
            axes[1, col].plot(xs, [table[x][1] for x in xs], "o-", label=label.replace("_", " "), color=COLOURS[label])  # fmt: skip
            axes[1, col].set_xlabel(xlabel)
    axes[0, 0].set_ylabel("translation error (%)")
    axes[1, 0].set_ylabel("rotation error (deg/100 m)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"sequence {name}: errors vs path length and vs speed")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path.name


def _history(run_dir, local: Path, remote: bool) -> list[dict]:
    """The records of the run's metrics.jsonl ([] without one; fetched into ``local`` from a
    URI): a damaged line is :class:`trainer.runlog.RunLogError` naming the run's file and the
    line; a last line cut short (a run being written, or killed while writing) is left out."""
    metrics_path = local / "metrics.jsonl"
    if remote:
        ckpt.download(ckpt.join(run_dir, "metrics.jsonl"), metrics_path)
    if not metrics_path.is_file():
        return []
    where = ckpt.describe(ckpt.join(run_dir, "metrics.jsonl")) if remote else None
    return read_records(metrics_path, where)[0]


def _loss_png(path: Path, history: list[dict]) -> str | None:
    """The loss curves of the run's "epoch" records (None without one)."""
    epochs = {}
    for r in history:
        if r.get("kind") == "epoch":
            epochs[r["epoch"]] = r  # a resumed run rewrites an epoch: the last one counts
    if not epochs:
        return None
    plt = _plt()
    xs = sorted(epochs)
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, label in (("train_loss", "train"), ("val_loss", "validation"), ("val_zero_motion_loss", "zero motion (validation)")):  # fmt: skip
        ys = [epochs[x].get(key) for x in xs]
        if any(y is not None for y in ys):
            ax.plot(xs, ys, "o-", label=label)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path.name


def _headers() -> str:
    """A ``<th>`` per registered metric, in the order tables show them: t_rel and its scale
    view (``core.metrics``) first, in every table of the page."""
    return "".join(f"<th>{html.escape(m.label)}</th>" for m in metric_registry.shown())


def _cells(value) -> str:
    """A ``<td>`` per registered metric (as :func:`_headers`), at its ``digits``; ``value(name)``
    gives each (None or NaN: ``-``)."""
    return "".join(f"<td>{m.format(value(m.name))}</td>" for m in metric_registry.shown())


SCALE_NOTE = (
    "<p class='note'>t_rel % is at metric scale, as the model's trajectory comes out; "
    "t_rel % (scale-aligned) after multiplying the estimate's positions by the least-squares "
    "scale fit (gt / est: above 1, the estimate is too short). One camera cannot measure scale: "
    "a monocular model's step lengths are a learned prior, so a large t_rel with a small "
    "scale-aligned one is an error of scale, both large an error of shape. r_rel does not "
    "depend on scale.</p>"
)


def _table(rows, first: str) -> str:
    e = html.escape
    out = [f"<table><tr><th>{e(first)}</th><th>sequence</th>{_headers()}</tr>"]
    for kind, name, r in rows:
        out.append(
            f"<tr><td>{e(kind.replace('_', ' '))}</td><td>{e(name)}</td>{_cells(r.value)}</tr>"
        )
    return "\n".join(out) + "</table>"


def _nan(v) -> float:
    """A database value for a plot: NULL (scored before the scale view, or no fit) -> NaN."""
    return float("nan") if v is None else float(v)


def _validation_png(path: Path, rows: list[dict]) -> str | None:
    """The validation curve per epoch and sequence (the eval service's): t_rel at metric scale
    (solid) and scale-aligned (dashed), r_rel, and the fitted scale (gt / est; 1 = right)."""
    seqs = sorted({r["sequence"] for r in rows if r["t_rel"] is not None})
    if not seqs:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for name in seqs:
        pts = sorted((r["epoch"], r["t_rel"], r["r_rel"], _nan(r.get("t_rel_scale_aligned")), _nan(r.get("scale_fit"))) for r in rows if r["sequence"] == name and r["t_rel"] is not None)  # fmt: skip
        x = [p[0] for p in pts]
        if any(r.get("split") == "generalisation" for r in rows if r["sequence"] == name):
            name = f"{name} (generalisation)"
        (line,) = axes[0].plot(x, [p[1] for p in pts], "o-", label=name)
        axes[0].plot(x, [p[3] for p in pts], "o--", color=line.get_color(), label=f"{name} (scale-aligned)")  # fmt: skip
        axes[1].plot(x, [p[2] for p in pts], "o-", color=line.get_color(), label=name)
        axes[2].plot(x, [p[4] for p in pts], "o-", color=line.get_color(), label=name)
    axes[0].set_ylabel("t_rel (%)")
    axes[0].set_title("solid: metric scale; dashed: scale-aligned", fontsize=9)
    axes[2].set_title("1 = the right scale; > 1: estimate too short", fontsize=9)
    axes[1].set_ylabel("r_rel (deg/100 m)")
    axes[2].set_ylabel("scale fit (gt / est)")
    axes[2].axhline(1.0, color="black", lw=0.8, ls=":")
    for ax in axes:
        ax.set_xlabel("epoch")
    axes[0].set_ylim(bottom=0)
    axes[1].set_ylim(bottom=0)
    axes[0].legend(fontsize=8, title="validation and generalisation")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path.name


def _html(
    run, rows, best, baseline_rows, figures, curves, on_disk, test_rows, test_missing, val_curve
) -> str:
    e = html.escape
    out = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>PoseConvGRU run {e(run)}</title>",
        "<style>body{font-family:sans-serif;margin:2em;max-width:1100px}table{border-collapse:"
        "collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}"
        "tr.best{background:#e6f4e6;font-weight:bold}p.note{color:#444;max-width:900px}img{max-width:100%;margin:0.5em 0}</style>",
        f"</head><body><h1>Run {e(run)}</h1>",
    ]
    out.append(
        f"<p>Best epoch by mean validation t_rel (model selection uses validation only): <b>{best[0]}</b> ({best[1]:.3f} %), checkpoint {ckpt.dir_name(best[0])}.</p>" if best else "<p>No scored epoch yet.</p>"
    )  # fmt: skip
    out.append(SCALE_NOTE)
    out.append("<h2>Validation and generalisation test: KITTI metrics per epoch</h2>"
               "<p class='note'>generalisation test: a world family training never drew from "
               "(data.generalisation_sequences), scored beside validation; only validation "
               "selects the best epoch.</p><table><tr><th>epoch</th><th>split</th><th>sequence</th>"
               f"{_headers()}<th>segments</th><th>checkpoint</th></tr>")  # fmt: skip
    for r in rows:
        cls = " class='best'" if best and r["epoch"] == best[0] else ""
        kept = "kept" if r["epoch"] in on_disk else "pruned"
        out.append(
            f"<tr{cls}><td>{r['epoch']}</td><td>{e(LABELS.get(r.get('split') or 'validation', ''))}</td>"
            f"<td>{e(r['sequence'])}</td>{_cells(r.get)}<td>{r['segments']}</td><td>{kept}</td></tr>"
        )
    out.append("</table>")
    if val_curve:
        out.append(f"<img src='{e(val_curve)}' alt='validation curve'>")
    out.append("<h2>Validation and generalisation baselines (same metric, same sequences)</h2>")
    out.append(_table(baseline_rows, "baseline"))
    out.append("<h2>Test (the selected epoch; never used for selection)</h2>")
    if test_rows:
        out.append(_table(test_rows, "model / baseline"))
    elif best is None:
        out.append("<p>No selected epoch yet.</p>")
    else:
        out.append("<p>The run has no test sequences in this store.</p>")
    if test_missing:
        out.append(
            f"<p>Test sequences not in the store (not scored): {e(', '.join(test_missing))}.</p>"
        )
    for name, pngs in figures.items():
        out.append(f"<h2>Sequence {e(name)}</h2>")
        out += [f"<img src='{e(p)}' alt='{e(p)}'>" for p in pngs]
    if curves:
        out.append(f"<h2>Loss</h2><img src='{e(curves)}' alt='loss curves'>")
    out.append("</body></html>")
    return "\n".join(out)
