"""The metrics a scored sequence carries: one registered :class:`Metric` each, in one list.

Every reader of metrics goes through this list, so adding one is one call and nothing else::

    register_metric(Metric(name="end_error", unit="m", compute=end_error))

* :func:`core.metrics.kitti_metrics` computes it (``KittiResult.extra``; ``as_dict`` and so the
  JSON of ``evaluate poses --json`` / ``evaluate checkpoint --json`` carry it);
* the eval database has a ``REAL`` column of its name in ``scores`` and ``nightly``
  (:mod:`core.evaldb` adds it when a database is opened; rows scored before it hold NULL);
* the eval service records it, prints it after t_rel, and merges its mean into a run's metrics
  during training (``val_NAME`` / ``gen_NAME``, where ``during_training``);
* nightly may track it (``metrics = [...]`` in its config) when it has a direction
  (``better``), stores it per night and shows it in ``summary.md``;
* the report's tables and the ``evaluate`` printers show it (``label``, ``digits``).

Where to register: a metric of the project goes at the end of this module, beside the KITTI
ones (every process that scores imports it: ``evaluate serve``, the eval service's Ray task
during training, nightly). One registered at run time (a test, a notebook) exists in that
process only.

The KITTI metrics (:data:`KITTI`) are the fields of :class:`core.metrics.KittiResult`, computed
by the devkit's segment code; their ``compute`` reads the field. They are part of the database
schema and cannot be unregistered. Registration order is the order of the database's columns
and of nightly's list; tables show t_rel with its scale view beside it, then the rest
(:func:`shown`).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

# No import of core.metrics, not even for type checking: it imports this module (the list it
# computes), and a loop of imports is what tests/test_layering.py forbids.

DIRECTIONS = ("lower", "higher", None)

RESERVED = frozenset(
    # columns of the eval database's tables that are not metrics, and KittiResult.as_dict
    # keys that are not registered metrics: a metric of one of these names would shadow them
    ("run", "epoch", "sha256", "sequence", "segments", "metrics", "time", "split", "night",
     "store", "path", "status", "worker", "claimed_at", "finished_at", "error", "frames",
     "estimated_frames", "trajectory", "align", "scale", "ate_scale_aligned", "by_length",
     "by_speed", "extra")
)  # fmt: skip

_NAME = re.compile(r"[a-z][a-z0-9_]*")


@dataclass(frozen=True)
class Metric:
    """One number of a scored sequence.

    ``name``: its key in results and JSON, its database column, its name in nightly's config
    (lower case, letters, digits and ``_``). ``unit``: as printed after a value (``"%"``,
    ``"deg/100m"``, ``"m"``; ``""`` for a ratio). ``compute(gt, est, result) -> float``: from
    the (N, 4, 4) ground truth and estimate as given to :func:`core.metrics.kitti_metrics`
    (float64, camera-to-world, metres; the estimate unaligned, NaN rows for frames it lacks)
    and their :class:`~core.metrics.KittiResult` (``result.align``: the alignment its numbers
    used; read them, do not modify them); NaN for "no value" (shown ``-``, stored NULL).
    ``better``: ``"lower"``, ``"higher"`` or None (neither: a fitted scale is best at 1),
    which nightly's regression check follows; None is not trackable. ``digits``: decimals in the report, nightly and the
    lines the commands print; ``precise_digits`` in ``evaluate poses``' table (default
    ``digits + 1``). ``title``: the printed name (default ``name``); ``label``: the column
    header (default ``"title unit"``). ``scale_view``: part of t_rel's scale view
    (``core.metrics``): shown beside t_rel, and last in ``evaluate poses``' table.
    ``during_training``: the eval service merges its mean per split into the run's metrics."""

    name: str
    unit: str
    compute: Callable[[Any, Any, Any], float]  # (gt (N,4,4), est (N,4,4), KittiResult)
    better: str | None = "lower"
    digits: int = 3
    precise_digits: int | None = None
    title: str = ""
    label: str = ""
    scale_view: bool = False
    during_training: bool = True
    doc: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME.fullmatch(self.name):
            raise ValueError(
                f"metric name {self.name!r}: lower-case letters, digits and _, starting with a "
                "letter (it names a database column)"
            )
        if self.better not in DIRECTIONS:
            raise ValueError(f"metric {self.name}: better={self.better!r}, expected {DIRECTIONS}")
        if not callable(self.compute):
            raise ValueError(f"metric {self.name}: compute must be callable (gt, est, result)")
        title = self.title or self.name
        object.__setattr__(self, "title", title)
        object.__setattr__(self, "label", self.label or f"{title} {self.unit}".strip())
        if self.precise_digits is None:
            object.__setattr__(self, "precise_digits", self.digits + 1)

    @property
    def lower_is_better(self) -> bool:
        return self.better == "lower"

    @property
    def trackable(self) -> bool:
        """Whether nightly can compare it between nights (it has a better direction)."""
        return self.better is not None

    def format(self, value, digits: int | None = None) -> str:
        """``value`` with ``digits`` decimals (default :attr:`digits`); ``-`` for None or NaN."""
        if value is None or value != value:
            return "-"
        return f"{value:.{self.digits if digits is None else digits}f}"

    def phrase(self, value, digits: int | None = None) -> str:
        """``ATE 1.234 m``: the metric in a line of text."""
        return f"{self.title} {self.format(value, digits)} {self.unit}".rstrip()


def result_field(name: str) -> Callable:
    """A ``compute`` that reads ``KittiResult.<name>`` (the KITTI metrics: computed by the
    devkit's segment code in :func:`core.metrics.kitti_metrics`)."""

    def compute(gt, est, result):
        return getattr(result, name)

    compute.__name__ = f"result_{name}"
    return compute


_REGISTRY: dict[str, Metric] = {}


def register_metric(metric: Metric, replace: bool = False) -> Metric:
    """Add ``metric`` to the list (see the module docstring); ``replace`` an entry of that name
    (not a KITTI one). Returns it."""
    if not isinstance(metric, Metric):
        raise TypeError(f"register_metric takes a Metric, got {type(metric).__name__}")
    name = metric.name
    if name in RESERVED:
        raise ValueError(f"metric name {name!r} is taken: it names a field that is no metric")
    if name in _REGISTRY and (not replace or name in KITTI):
        raise ValueError(
            f"metric {name!r} is registered already"
            + ("" if name in KITTI else " (replace=True to redefine it)")
        )
    _REGISTRY[name] = metric
    return metric


def unregister_metric(name: str) -> None:
    """Remove a registered metric (tests; a plugin unloaded). The KITTI ones stay: they are
    part of the database schema. Its database columns stay too, unread."""
    if name in KITTI:
        raise ValueError(f"{name} is a KITTI metric: part of the schema, it cannot be removed")
    if name not in _REGISTRY:
        raise KeyError(f"no metric {name!r} is registered")
    del _REGISTRY[name]


def registered() -> tuple[Metric, ...]:
    """Every metric, in registration order (the database's and nightly's order)."""
    return tuple(_REGISTRY.values())


def names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def get(name: str) -> Metric:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"no metric {name!r}; registered: {', '.join(_REGISTRY)}") from None


def extras() -> tuple[Metric, ...]:
    """The registered metrics beyond the KITTI ones (:func:`core.metrics.kitti_metrics`
    computes these with their ``compute``)."""
    return tuple(m for m in _REGISTRY.values() if m.name not in KITTI)


def trackable() -> tuple[str, ...]:
    """Names nightly may track: the metrics with a better direction, in registration order."""
    return tuple(m.name for m in _REGISTRY.values() if m.trackable)


def shown() -> tuple[Metric, ...]:
    """The order tables show metrics in: t_rel, its scale view beside it, then the rest in
    registration order (so a reader sees an error of scale next to the number it explains)."""
    ms = registered()
    first = [m for m in ms if m.name == "t_rel"]
    view = [m for m in ms if m.scale_view]
    return (*first, *view, *(m for m in ms if m.name != "t_rel" and not m.scale_view))


def after_t_rel() -> tuple[Metric, ...]:
    """What a line of text says after t_rel's phrase (``core.text.t_rel_words``, which carries
    the scale view): every other metric, in registration order."""
    return tuple(m for m in _REGISTRY.values() if m.name != "t_rel" and not m.scale_view)


def phrases(metrics: Iterable[Metric], value: Callable[[str], object], digits=None) -> str:
    """``"  r_rel 1.234 deg/100m  ATE 5.678 m"``: each metric's phrase, two spaces before each
    (empty for none); ``value(name)`` gives its value, ``digits`` overrides each's own."""
    return "".join(f"  {m.phrase(value(m.name), digits)}" for m in metrics)


def mean_of_values(values: Iterable) -> float | None:
    """The mean of ``values`` without None and NaN (no value: a sequence too short for a
    segment, an estimate that stands still), summed in their order; None when none is left."""
    kept = [v for v in values if v is not None and v == v]
    return sum(kept) / len(kept) if kept else None


KITTI = ("t_rel", "r_rel", "ate", "t_rel_scale_aligned", "scale_fit")
"""The devkit's numbers (``core.metrics``): fields of KittiResult and columns of the eval
database since its first versions."""

for _m in (
    Metric("t_rel", "%", result_field("t_rel"), title="t_rel",
           doc="mean translation error over the 100-800 m segments, at metric scale"),
    Metric("r_rel", "deg/100m", result_field("r_rel"),
           doc="mean rotation error over the segments"),
    Metric("ate", "m", result_field("ate"), title="ATE", precise_digits=3,
           during_training=False,  # metres grow with a sequence's length: no mean of them
           doc="RMSE of positions after the alignment"),
    Metric("t_rel_scale_aligned", "%", result_field("t_rel_scale_aligned"),
           title="t_rel (scale-aligned)", label="t_rel % (scale-aligned)", scale_view=True,
           doc="t_rel after the least-squares scale fit"),
    Metric("scale_fit", "", result_field("scale_fit"), better=None, title="scale fit",
           scale_view=True, doc="the least-squares scale gt / est (1: the right scale)"),
):  # fmt: skip
    register_metric(_m)
del _m
