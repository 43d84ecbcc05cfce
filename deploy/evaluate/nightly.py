"""``evaluate nightly --config nightly.toml``: score the newest checkpoint of each configured
run on the registered eval stores, compare with earlier nights, fail on a regression.

Config (TOML)::

    db = "/var/lib/poseconvgru/eval.sqlite"      # the eval database (shared with the service)
    out = "/var/lib/poseconvgru/nightly"         # NIGHT/ folders: trajectories, summary (or
                                                 # s3://bucket/nightly: uploaded)
    threshold = 0.05                             # relative worsening that counts as regression
    metrics = ["t_rel", "r_rel"]                 # tracked; also ate, t_rel_scale_aligned and
                                                 # any registered metric with a direction

    [[runs]]
    name = "paper"
    run_dir = "/shared/runs/paper"               # or s3://bucket/runs/paper

    [[stores]]
    name = "kitti-test"
    store = "/shared/stores/kitti"               # or s3://bucket/stores/kitti
    sequences = ["03", "04", "05", "06", "07", "10"]

Each night's numbers go into the ``nightly`` table of the eval database (``core.evaldb``:
night, run, epoch, sha256, store, sequence, segments and every registered metric of
``core.metric_registry``: t_rel at metric scale and after the least-squares scale fit, that fit
(gt / est), r_rel, ATE, and any metric registered beyond them), read and written through
:class:`~core.evaldb.EvalDB`'s methods only. A tracked metric regresses when it is worse (in
its ``better`` direction) than the previous night's value or the best value so far by more than
``threshold`` (relative); every regression is named (run, store, sequence, metric, values) and
the command exits 3. ``OUT/NIGHT/summary.json`` and ``summary.md`` hold the night's table, and
``OUT/NIGHT/RUN/report/report.html`` each run's report (``evaluate report``: metrics per epoch,
the baselines, the figures) on the first registered store.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import tempfile
import tomllib
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from core import metric_registry
from core.errors import PoseConvGRUError, unknown_keys
from core.evaldb import EvalDB, finite_or_none
from trainer import checkpoint as ckpt

EXIT_REGRESSION = 3


class NightlyConfigError(PoseConvGRUError):
    """The nightly config is missing a field or has one of the wrong kind."""


@dataclass
class NightlyConfig:
    db: str
    out: str
    runs: list[dict]
    stores: list[dict]
    threshold: float = 0.05
    metrics: list[str] = field(default_factory=lambda: ["t_rel", "r_rel"])

    @staticmethod
    def load(path: str | Path) -> NightlyConfig:
        try:
            raw = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise NightlyConfigError(f"{path}: cannot read the nightly config ({exc})") from None
        fields = {f.name for f in dataclasses.fields(NightlyConfig)}
        msg = unknown_keys(raw, fields)
        if msg:  # a misspelt key (treshold) must not pass as "use the default"
            raise NightlyConfigError(f"{path}: {msg}")
        for key in ("db", "out", "runs", "stores"):
            if key not in raw:
                raise NightlyConfigError(f"{path}: missing '{key}' (see evaluate nightly --help)")
        tables = {
            "runs": ({"name", "run_dir"}, set()),
            "stores": ({"name", "store"}, {"sequences"}),
        }
        for key, (need, optional) in tables.items():
            if not isinstance(raw[key], list) or not all(isinstance(t, dict) for t in raw[key]):
                raise NightlyConfigError(f"{path}: '{key}' must be a list of tables ([[{key}]])")
            for i, t in enumerate(raw[key]):
                msg = unknown_keys(t, need | optional, f" in {key}[{i}]")
                if msg:
                    raise NightlyConfigError(f"{path}: {msg}")
                if not need <= set(t):
                    raise NightlyConfigError(
                        f"{path}: {key}[{i}] needs {' and '.join(sorted(need))}"
                    )
        threshold = raw.get("threshold", 0.05)
        if (
            isinstance(threshold, bool)
            or not isinstance(threshold, (int, float))
            or not (0 < threshold < 10)
        ):
            raise NightlyConfigError(
                f"{path}: threshold must be a number > 0 and < 10 (a relative regression: "
                "0.05 = 5 %), "
                f"got {threshold!r}"
            )
        trackable = metric_registry.trackable()
        bad = set(raw.get("metrics", [])) - set(trackable)
        if bad:
            raise NightlyConfigError(
                f"{path}: unknown metrics {sorted(bad)}; {', '.join(trackable)}"
            )
        return NightlyConfig(**raw)


@dataclass
class NightResult:
    night: str
    rows: list[dict]
    regressions: list[str]
    compared_with: str | None


def run_nightly(config: str | Path, night: str | None = None, log=print) -> NightResult:
    """One night: see the module docstring. ``night`` defaults to the current UTC time."""
    from deploy.evaluate.checkpoint import evaluate_checkpoint

    cfg = NightlyConfig.load(config)
    # UTC to the microsecond: names sort in time order, and two runs never share one
    night = night or datetime.now(UTC).strftime("%Y-%m-%dT%H-%M-%S.%fZ")
    db = EvalDB(cfg.db)
    previous = db.previous_night(night)
    keys = db.nightly_keys()  # a row's keys, in the table's order (summary.json's too)
    rows, regressions = [], []
    # Runs and stores may be URIs (s3://...: checkpoints and shards are read through
    # pyarrow.fs); so may ``out``: the night is written to a local folder, then uploaded.
    remote_out = ckpt.is_uri(cfg.out)
    staging = Path(tempfile.mkdtemp(prefix="nightly-")) if remote_out else None
    out_root = (staging if remote_out else Path(cfg.out)) / night
    for run in cfg.runs:
        found = ckpt.newest_valid(run["run_dir"], log=log)
        if found is None:
            raise NightlyConfigError(f"run {run['name']}: no valid checkpoint in {run['run_dir']}")
        directory, state = found
        meta = ckpt.read_meta(directory)
        for st in cfg.stores:
            out = out_root / run["name"] / st["name"]
            scores = evaluate_checkpoint(directory, st["store"], st.get("sequences"), out)
            for s in scores:
                if s.result is None:
                    continue
                r = s.result
                values = {
                    "night": night, "run": run["name"], "epoch": int(meta["epoch"]),
                    "sha256": meta["sha256"], "store": st["name"], "sequence": s.sequence,
                    "segments": r.segments,
                    **{m.name: finite_or_none(r.value(m.name)) for m in metric_registry.registered()},
                }  # fmt: skip
                row = {k: values[k] for k in keys}
                regressions += _compare(db, row, previous, cfg)
                rows.append(row)
    db.record_night(rows)
    db.close()
    _write_summary(out_root, night, rows, regressions, previous)
    # Each run's report (metrics per epoch, baselines, figures) beside the night's summary.
    from deploy.evaluate.report import write_report

    for run in cfg.runs:
        st = cfg.stores[0]
        write_report(run["run_dir"], cfg.db, st["store"], st.get("sequences"), out_root / run["name"] / "report")  # fmt: skip
    if remote_out:
        from deploy.remote import upload_folder

        upload_folder(out_root, f"{cfg.out.rstrip('/')}/{night}")
        shutil.rmtree(staging, ignore_errors=True)
        log(f"nightly: the night's summary, trajectories and reports are in {cfg.out}/{night}")
    return NightResult(night, rows, regressions, previous)


def _compare(db: EvalDB, row: dict, previous: str | None, cfg: NightlyConfig) -> list[str]:
    found = []
    key = (row["run"], row["store"], row["sequence"])
    for m in cfg.metrics:
        value = row[m]
        if value is None:
            continue
        prev = None if previous is None else db.night_value(previous, *key, m)
        best = db.best_night_value(*key, m)
        for label, ref in (("the previous night", prev), ("the best so far", best)):
            if ref is not None and _worse(metric_registry.get(m), value, ref, cfg.threshold):
                found.append(
                    f"run {row['run']} (epoch {row['epoch']}), store {row['store']}, sequence "
                    f"{row['sequence']}: {m} {value:.4f} is worse than {label} ({ref:.4f}) by "
                    f"more than {cfg.threshold:.0%}"
                )
    return found


def _worse(metric: metric_registry.Metric, value: float, ref: float, threshold: float) -> bool:
    """Whether ``value`` is worse than ``ref`` by more than ``threshold`` (relative) in the
    metric's direction; 1e-12 absorbs a last-bit difference of an unchanged number."""
    if metric.better == "higher":
        return value < ref * (1 - threshold) - 1e-12
    return value > ref * (1 + threshold) + 1e-12


def _write_summary(out: Path, night, rows, regressions, previous) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(
        json.dumps(
            {"night": night, "previous": previous, "rows": rows, "regressions": regressions},
            indent=1,
        )
    )
    lines = [
        f"# Nightly evaluation {night}",
        "",
        f"Compared with: {previous or 'no earlier night'}",
        "",
    ]
    shown = metric_registry.shown()
    head = ["run", "epoch", "store", "sequence", *(m.label for m in shown)]
    lines += [f"| {' | '.join(head)} |", f"|{'---|' * len(head)}"]
    for r in rows:
        cells = [r["run"], r["epoch"], r["store"], r["sequence"]]
        cells += [m.format(r.get(m.name)) for m in shown]
        lines.append(f"| {' | '.join(str(c) for c in cells)} |")
    lines += ["", "t_rel is at metric scale; the scale-aligned one after the least-squares "
              "scale fit (gt / est): a gap between them is an error of scale, not of shape."]  # fmt: skip
    lines += ["", "## Regressions", ""] + ([f"- {x}" for x in regressions] or ["none"])
    (out / "summary.md").write_text("\n".join(lines) + "\n")
