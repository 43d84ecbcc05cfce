"""Camera poses from a ROS TF tree (``/tf`` and ``/tf_static``, ``tf2_msgs/msg/TFMessage``).

A TF tree is a set of edges ``parent -> child``, each carrying ``T_parent_child``: the 4x4
float64 transform that maps points in the child frame to the parent frame (metres), i.e. the
pose of the child in the parent. Composing the edges on the path from a world frame down to a
camera frame gives ``T_world_camera``, the camera-to-world pose the store wants. For a chain
that ends in a ROS ``*_optical_frame`` (REP 103: x right, y down, z forward) that pose is in
KITTI camera axes directly; a chain that ends in a body-style ``camera_link`` (x forward,
y left, z up) needs :func:`ingest.mcap.poses.body_to_optical` on top.

Edges published on ``/tf_static`` are *static*: one transform, valid at every time (the last
one published wins, as a latched republish replaces it). Edges on ``/tf`` are *dynamic*: a
time series, interpolated at a query stamp with the same rule as
:func:`ingest.mcap.poses.associate_poses` (linear translation, slerp rotation; a stamp outside
the samples' range, or between two samples more than ``max_gap_ns`` apart, gets no pose). Like
tf2, each dynamic edge is interpolated in its own parent -> child direction and only then
inverted when a path goes up the tree.

Three ways in: :func:`transforms_of` turns one decoded message into :class:`TfSample` objects
(then :meth:`TfTree.from_samples`), and :class:`TfCollector` keeps the same numbers as columns
(no 4x4 per sample; the quaternions become matrices in one vectorised step) for a scan that
sees tens of thousands of transforms. Both read messages by attribute only, so they take the
``mcap_ros2`` decoder's objects and the ``rosbags`` typestore's dataclasses (ROS 1 and 2) alike.

Frame names lose a leading ``/`` (ROS 1 tf wrote ``/base_link``; tf2 strips it), in the
messages and in the names asked for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from core.geometry import invert_rigid
from ingest.errors import IngestError
from ingest.mcap.poses import associate_poses

__all__ = [
    "TfCollector",
    "TfEdge",
    "TfSample",
    "TfStep",
    "TfTree",
    "TfTreeError",
    "quaternion_matrices",
    "transforms_of",
]

_NS = 1_000_000_000


class TfTreeError(IngestError):
    """The TF of a recording cannot give the pose asked for: a frame with two parents, a cycle,
    an unknown frame, no path between two frames, or no single root to default the world to.
    The message names the recording, the frames involved and the option to pass."""


@dataclass(eq=False)
class TfSample:
    """One transform of a TFMessage.

    ``stamp_ns``: header stamp, integer ns (ROS time: sim time or since 1970, as recorded).
    ``parent`` / ``child``: frame names without a leading "/". ``T``: (4, 4) float64
    ``T_parent_child`` (child-to-parent; metres), rotation from the normalised quaternion.
    ``static``: from ``/tf_static``.
    """

    stamp_ns: int
    parent: str
    child: str
    T: np.ndarray
    static: bool


@dataclass(eq=False)
class TfEdge:
    """The edge ``parent -> child`` of a tree: ``stamps_ns`` (n,) int64 strictly increasing and
    ``T`` (n, 4, 4) float64 ``T_parent_child`` at those stamps. A static edge has n = 1 (its
    stamp is the one it was published with, and it holds at every time)."""

    parent: str
    child: str
    static: bool
    stamps_ns: np.ndarray
    T: np.ndarray

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    @property
    def rate_hz(self) -> float | None:
        """Mean sample rate of a dynamic edge, (n - 1) / span; None when static or n < 2."""
        n = len(self)
        if self.static or n < 2:
            return None
        span = int(self.stamps_ns[-1] - self.stamps_ns[0])
        return (n - 1) * _NS / span

    def label(self) -> str:
        if self.static:
            return "static"
        rate = self.rate_hz
        n = len(self)
        if rate is None:
            return f"dynamic, {n} sample"
        span = (int(self.stamps_ns[-1]) - int(self.stamps_ns[0])) / _NS
        return f"dynamic, {n} samples, {rate:.1f} Hz over {span:.1f} s"


class TfStep(NamedTuple):
    """One step of a path: ``edge``, taken as ``T_parent_child`` (down the tree) or, with
    ``inverse``, as its inverse ``T_child_parent`` (up the tree)."""

    edge: TfEdge
    inverse: bool


# --------------------------------------------------------------------------------------------------
# Messages -> numbers


def _frame(name) -> str:
    return str(name).lstrip("/")


def _stamp_ns(stamp) -> int:
    """``builtin_interfaces/Time`` (``sec``, ``nanosec``; also what rosbags gives for ROS 1) as
    integer ns; genpy's ROS 1 ``secs`` / ``nsecs`` are read too."""
    sec = getattr(stamp, "sec", None)
    if sec is None:
        return int(stamp.secs) * _NS + int(stamp.nsecs)
    return int(sec) * _NS + int(stamp.nanosec)


def _parse(tr) -> tuple[int, str, str, tuple[float, ...]] | str:
    """``(stamp_ns, parent, child, (tx, ty, tz, qx, qy, qz, qw) normalised)`` of one
    ``geometry_msgs/TransformStamped``, or the reason it is skipped (a key of ``skipped``)."""
    parent, child = _frame(tr.header.frame_id), _frame(tr.child_frame_id)
    if not parent or not child:
        return "empty_frame_id"
    if parent == child:  # tf2 refuses these too (TF_SELF_TRANSFORM); it would be a 1-cycle
        return "self_transform"
    t, q = tr.transform.translation, tr.transform.rotation
    v = (float(t.x), float(t.y), float(t.z))
    qv = (float(q.x), float(q.y), float(q.z), float(q.w))
    if not all(math.isfinite(x) for x in v):
        return "non_finite_translation"
    norm = math.sqrt(sum(x * x for x in qv))
    if not (math.isfinite(norm) and norm > 1e-12):
        return "bad_quaternion"
    return _stamp_ns(tr.header.stamp), parent, child, v + tuple(x / norm for x in qv)


def quaternion_matrices(values) -> np.ndarray:
    """(N, 4, 4) float64 transforms from (N, 7) rows ``tx, ty, tz, qx, qy, qz, qw`` (ROS order,
    Hamilton, unit quaternions: normalise first)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1, 7)
    x, y, z, w = v[:, 3], v[:, 4], v[:, 5], v[:, 6]
    T = np.zeros((v.shape[0], 4, 4))
    T[:, 0, 0] = 1 - 2 * (y * y + z * z)
    T[:, 0, 1] = 2 * (x * y - z * w)
    T[:, 0, 2] = 2 * (x * z + y * w)
    T[:, 1, 0] = 2 * (x * y + z * w)
    T[:, 1, 1] = 1 - 2 * (x * x + z * z)
    T[:, 1, 2] = 2 * (y * z - x * w)
    T[:, 2, 0] = 2 * (x * z - y * w)
    T[:, 2, 1] = 2 * (y * z + x * w)
    T[:, 2, 2] = 1 - 2 * (x * x + y * y)
    T[:, :3, 3] = v[:, :3]
    T[:, 3, 3] = 1.0
    return T


def transforms_of(msg, static: bool, skipped: dict | None = None) -> list[TfSample]:
    """The transforms of one decoded ``tf2_msgs/msg/TFMessage`` as :class:`TfSample` objects.

    ``static``: the message came from ``/tf_static``. A transform with a zero or non-finite
    quaternion, a non-finite translation, an empty frame name or parent == child is left out;
    when ``skipped`` (a dict) is given, ``skipped[reason] += 1`` counts it.
    """
    out = []
    for tr in msg.transforms:
        parsed = _parse(tr)
        if isinstance(parsed, str):
            if skipped is not None:
                skipped[parsed] = skipped.get(parsed, 0) + 1
            continue
        stamp, parent, child, v = parsed
        out.append(TfSample(stamp, parent, child, quaternion_matrices(v)[0], bool(static)))
    return out


@dataclass
class TfCollector:
    """Columns of every transform seen during a scan: ``add(msg, static)`` per TFMessage, then
    ``tree(where)``. Plain lists (picklable, a few dozen bytes a transform); frame names are
    interned. Order matters as in :meth:`TfTree.from_samples`: add messages in log order."""

    names: list[str] = field(default_factory=list)
    stamps_ns: list[int] = field(default_factory=list)
    parent: list[int] = field(default_factory=list)
    child: list[int] = field(default_factory=list)
    static: list[bool] = field(default_factory=list)
    values: list[tuple[float, ...]] = field(default_factory=list)
    skipped: dict[str, int] = field(default_factory=dict)
    _ids: dict[str, int] = field(default_factory=dict, repr=False)

    def _id(self, name: str) -> int:
        i = self._ids.get(name)
        if i is None:
            i = self._ids[name] = len(self.names)
            self.names.append(name)
        return i

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def add(self, msg, static: bool) -> int:
        """Append the transforms of one TFMessage; returns how many were kept."""
        kept = 0
        for tr in msg.transforms:
            parsed = _parse(tr)
            if isinstance(parsed, str):
                self.skipped[parsed] = self.skipped.get(parsed, 0) + 1
                continue
            stamp, parent, child, v = parsed
            self.stamps_ns.append(stamp)
            self.parent.append(self._id(parent))
            self.child.append(self._id(child))
            self.static.append(bool(static))
            self.values.append(v)
            kept += 1
        return kept

    def tree(self, where: str) -> TfTree:
        """The :class:`TfTree` of everything added (see :meth:`TfTree.from_samples`)."""
        n = len(self)
        return TfTree._build(
            where,
            self.names,
            np.array(self.stamps_ns, dtype=np.int64).reshape(n),
            np.array(self.parent, dtype=np.int64).reshape(n),
            np.array(self.child, dtype=np.int64).reshape(n),
            np.array(self.static, dtype=bool).reshape(n),
            quaternion_matrices(np.array(self.values, dtype=np.float64).reshape(n, 7)),
            dict(self.skipped),
        )


# --------------------------------------------------------------------------------------------------
# The tree


class TfTree:
    """The TF tree of one recording: one parent per child, no cycles (checked on building).

    ``where`` (the recording's name) starts every error message. ``skipped``: counts of the
    transforms left out while reading (reason -> count).
    """

    def __init__(self, where: str, edges: dict[str, TfEdge], skipped: dict[str, int]):
        self.where = where
        self.skipped = dict(skipped)
        self._edges = edges  # child -> the edge to its parent
        frames = set(edges)
        frames.update(e.parent for e in edges.values())
        self._frames = sorted(frames)
        self._children: dict[str, list[str]] = {f: [] for f in self._frames}
        for child in sorted(edges):
            self._children[edges[child].parent].append(child)

    # ---- building

    @classmethod
    def from_samples(cls, samples, where: str, skipped: dict | None = None) -> TfTree:
        """The tree of ``samples`` (:class:`TfSample`, in log order).

        A static pair (parent, child) keeps its last sample; a dynamic pair is a time series
        sorted by stamp, of several samples at one stamp the first. Raises :class:`TfTreeError`
        for a child with two parents (static or dynamic), a pair published both static and
        dynamic, or a cycle.
        """
        samples = list(samples)
        ids: dict[str, int] = {}
        names: list[str] = []

        def _id(name: str) -> int:
            name = _frame(name)
            if name not in ids:
                ids[name] = len(names)
                names.append(name)
            return ids[name]

        n = len(samples)
        parents = np.array([_id(s.parent) for s in samples], dtype=np.int64).reshape(n)
        children = np.array([_id(s.child) for s in samples], dtype=np.int64).reshape(n)
        stamps = np.array([int(s.stamp_ns) for s in samples], dtype=np.int64).reshape(n)
        static = np.array([bool(s.static) for s in samples], dtype=bool).reshape(n)
        T = np.array([np.asarray(s.T, dtype=np.float64) for s in samples]).reshape(n, 4, 4)
        return cls._build(where, names, stamps, parents, children, static, T, skipped or {})

    @classmethod
    def _build(cls, where, names, stamps, parents, children, static, T, skipped) -> TfTree:
        F = max(len(names), 1)
        key = parents * F + children
        edges: dict[str, list[TfEdge]] = {}  # child -> its edges (more than one is an error)
        kinds: dict[tuple[str, str], set[str]] = {}

        # Static: the last sample of each pair (a later /tf_static message replaces the former).
        idx = np.flatnonzero(static)
        if idx.size:
            rev = idx[::-1]
            _, first_in_rev = np.unique(key[rev], return_index=True)
            for i in rev[first_in_rev]:
                p, c = names[parents[i]], names[children[i]]
                kinds.setdefault((c, p), set()).add("static")
                edges.setdefault(c, []).append(
                    TfEdge(p, c, True, stamps[i : i + 1].copy(), T[i : i + 1].copy())
                )

        # Dynamic: sorted by (pair, stamp, arrival); of equal stamps the first to arrive.
        idx = np.flatnonzero(~static)
        if idx.size:
            order = idx[np.lexsort((idx, stamps[idx], key[idx]))]
            k, s = key[order], stamps[order]
            new_pair = np.concatenate([[True], k[1:] != k[:-1]])
            keep = new_pair | np.concatenate([[True], s[1:] != s[:-1]])
            order, new_pair = order[keep], new_pair[keep]
            starts = np.flatnonzero(new_pair)
            ends = np.append(starts[1:], order.size)
            for a, b in zip(starts, ends, strict=True):
                rows = order[a:b]
                p, c = names[parents[rows[0]]], names[children[rows[0]]]
                kinds.setdefault((c, p), set()).add("dynamic")
                edges.setdefault(c, []).append(TfEdge(p, c, False, stamps[rows], T[rows]))

        for (c, p), kind in kinds.items():
            if len(kind) > 1:
                raise TfTreeError(
                    f"{where}: TF edge {p!r} -> {c!r} is published both on /tf_static and on "
                    "/tf; a transform must be either static or dynamic"
                )
        single: dict[str, TfEdge] = {}
        for c, found in edges.items():
            if len(found) > 1:
                which = " and ".join(
                    f"{e.parent!r} ({'static' if e.static else 'dynamic'})"
                    for e in sorted(found, key=lambda e: e.parent)
                )
                raise TfTreeError(
                    f"{where}: TF frame {c!r} is published with {len(found)} parents, {which}; "
                    "each frame must have exactly one parent"
                )
            single[c] = found[0]
        cls._check_cycles(where, single)
        return cls(where, single, skipped)

    @staticmethod
    def _check_cycles(where: str, edges: dict[str, TfEdge]) -> None:
        # One parent per child: walking up from each frame either reaches a root or loops.
        done: set[str] = set()
        for start in sorted(edges):
            chain: list[str] = []
            on_chain: set[str] = set()
            f = start
            while f in edges and f not in done:
                if f in on_chain:
                    # chain runs child -> parent; written parent -> child from the first
                    # name in sorted order, back to it
                    ring = chain[chain.index(f) :][::-1]
                    i = ring.index(min(ring))
                    ring = ring[i:] + ring[:i]
                    names = " -> ".join([*ring, ring[0]])
                    raise TfTreeError(
                        f"{where}: TF has a cycle: {names}; a TF tree needs each frame to lead "
                        "up to a root"
                    )
                chain.append(f)
                on_chain.add(f)
                f = edges[f].parent
            done.update(chain)

    # ---- structure

    @property
    def frames(self) -> list[str]:
        """Every frame name, sorted."""
        return list(self._frames)

    @property
    def edges(self) -> list[TfEdge]:
        """Every edge, sorted by child."""
        return [self._edges[c] for c in sorted(self._edges)]

    def roots(self) -> list[str]:
        """The frames with no parent, sorted."""
        return [f for f in self._frames if f not in self._edges]

    @property
    def root(self) -> str:
        """The only root: the default world frame. TfTreeError when the tree is empty or has
        several roots (the message lists them)."""
        roots = self.roots()
        if len(roots) == 1:
            return roots[0]
        if not roots:
            raise TfTreeError(
                f"{self.where}: no TF transforms (nothing usable on /tf or /tf_static{self._skipped_note()}), so no world frame"
            )
        raise TfTreeError(
            f"{self.where}: TF has {len(roots)} separate trees, roots {', '.join(roots)}, so "
            f"there is no default world frame; pass --world-frame (one of: {', '.join(roots)}; "
            f"frames: {', '.join(self._frames)})"
        )

    def parent(self, frame: str) -> str | None:
        edge = self._edges.get(_frame(frame))
        return None if edge is None else edge.parent

    def _ancestry(self, frame: str) -> list[str]:
        """``[frame, parent, grandparent, ..., root]``."""
        chain = [frame]
        while chain[-1] in self._edges:
            chain.append(self._edges[chain[-1]].parent)
        return chain

    def _skipped_note(self) -> str:
        if not self.skipped:
            return ""
        return "; skipped " + ", ".join(f"{n} {why}" for why, n in sorted(self.skipped.items()))

    def _frames_note(self) -> str:
        if not self._frames:
            return "the recording has no TF frames"
        return f"TF frames: {', '.join(self._frames)} (roots: {', '.join(self.roots())})"

    def _known(self, frame: str, option: str) -> str:
        name = _frame(frame)
        if name not in self._children:
            raise TfTreeError(
                f"{self.where}: no TF frame {name!r}; {self._frames_note()}; pass {option} one "
                "of them"
            )
        return name

    def path(self, world: str | None, frame: str) -> list[TfStep]:
        """Steps from ``world`` (None: :attr:`root`) to ``frame`` such that
        ``T_world_frame`` = product of the steps' transforms, left to right.

        When ``world`` is an ancestor of ``frame`` every step goes down (``inverse`` False).
        Otherwise the path goes up from ``world`` to the lowest common ancestor (inverse steps)
        and down from there. TfTreeError for an unknown frame or two frames in separate trees.
        """
        world = self.root if world is None else self._known(world, "--world-frame")
        frame = self._known(frame, "--camera-frame")
        up, down = self._ancestry(world), self._ancestry(frame)
        common = set(up)
        lca = next((f for f in down if f in common), None)
        if lca is None:
            raise TfTreeError(
                f"{self.where}: no TF path from {world!r} to {frame!r}: they are in separate "
                f"trees (roots {up[-1]!r} and {down[-1]!r}); pass a --world-frame above "
                f"{frame!r} (one of: {', '.join(down[1:]) or 'none, it is a root'}); "
                f"{self._frames_note()}"
            )
        steps = [TfStep(self._edges[f], True) for f in up[: up.index(lca)]]
        steps += [TfStep(self._edges[f], False) for f in reversed(down[: down.index(lca)])]
        return steps

    @staticmethod
    def _path_text(world: str, steps: list[TfStep]) -> str:
        """``"odom -> base_link -> camera_link"``; an upward step is written ``child <- parent``
        (the arrow always points from parent to child)."""
        text = world
        for step in steps:
            e = step.edge
            text += f" <- {e.parent}" if step.inverse else f" -> {e.child}"
        return text

    def describe(self) -> str:
        """A printable indented tree, one frame a line, its edge from its parent marked
        ``static`` or ``dynamic`` with sample count and mean rate in Hz."""
        n_static = sum(e.static for e in self._edges.values())
        lines = [
            f"TF tree of {self.where}: {len(self._frames)} frames, {n_static} static and "
            f"{len(self._edges) - n_static} dynamic transforms, roots: "
            f"{', '.join(self.roots()) or 'none'}{self._skipped_note()}"
        ]

        def walk(f: str, depth: int) -> None:
            edge = self._edges.get(f)
            label = "(root)" if edge is None else f"[{edge.label()}]"
            lines.append(f"{'  ' * depth}{f}  {label}")
            for c in self._children[f]:
                walk(c, depth + 1)

        for r in self.roots():
            walk(r, 1)
        return "\n".join(lines)

    # ---- poses

    def static_transform(self, parent_frame: str, child_frame: str) -> np.ndarray | None:
        """(4, 4) ``T_parent_child`` when every edge between the two frames is static, else
        None. TfTreeError for an unknown frame or no path."""
        M = np.eye(4)
        for step in self.path(parent_frame, child_frame):
            if not step.edge.static:
                return None
            T = step.edge.T[0]
            M = M @ (invert_rigid(T) if step.inverse else T)
        return M

    def poses_at(
        self, world: str | None, frame: str, stamps_ns, max_gap_ns: int = 200_000_000
    ) -> tuple[np.ndarray, dict]:
        """``T_world_frame`` (N, 4, 4) float64 at the stamps (N,) (integer ns, the clock of the
        TF stamps), NaN rows where a stamp gets none, and a report.

        Static edges hold at every stamp. Each dynamic edge is interpolated at each stamp by
        :func:`ingest.mcap.poses.associate_poses` (a sample at the stamp is taken exactly,
        otherwise linear translation, slerp rotation between the bracketing samples); a stamp
        outside an edge's sample range, or whose bracketing samples are more than
        ``max_gap_ns`` apart, gets NaN.

        Report: ``frames`` (N), ``with_pose``, ``outside_range``, ``gap_too_large`` (a stamp
        counts once, under the first edge along the path that drops it), ``path`` (the
        frames, ``"odom -> base_link -> camera_link -> camera_optical_frame"``), ``world``,
        ``frame``, ``dropped_by`` ({edge "parent -> child": stamps it dropped first}).
        """
        stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        world = self.root if world is None else _frame(world)
        steps = self.path(world, frame)
        n = stamps.shape[0]
        out = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        dropped = np.zeros(n, dtype=bool)
        outside = np.zeros(n, dtype=bool)
        dropped_by: dict[str, int] = {}
        fixed = np.eye(4)  # product of the static steps since the last dynamic one
        for step in steps:
            e = step.edge
            if e.static:
                fixed = fixed @ (invert_rigid(e.T[0]) if step.inverse else e.T[0])
                continue
            live = np.flatnonzero(~dropped)
            P, _ = associate_poses(stamps[live], e.stamps_ns, e.T, max_gap_ns)
            lost = np.isnan(P[:, 0, 0])
            if lost.any():
                s = stamps[live[lost]]
                # associate_poses drops a stamp for exactly these two reasons
                out_of_range = (s < e.stamps_ns[0]) | (s > e.stamps_ns[-1])
                outside[live[lost][out_of_range]] = True
                dropped[live[lost]] = True
                dropped_by[f"{e.parent} -> {e.child}"] = int(lost.sum())
            keep = live[~lost]
            Pk = P[~lost]
            out[keep] = (out[keep] @ fixed) @ (invert_rigid(Pk) if step.inverse else Pk)
            fixed = np.eye(4)
        out = out @ fixed
        out[:, 3, :] = (0.0, 0.0, 0.0, 1.0)  # exact bottom rows after the products
        out[dropped] = np.nan
        report = {
            "frames": int(n),
            "with_pose": int(n - dropped.sum()),
            "outside_range": int(outside.sum()),
            "gap_too_large": int((dropped & ~outside).sum()),
            "path": self._path_text(world, steps),
            "world": world,
            "frame": _frame(frame),
            "dropped_by": dropped_by,
        }
        return out, report
