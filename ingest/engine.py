"""The ingest engine: sources cut into chunks of frames, one shard per chunk, written by a pool.

1. A *source* (KITTI folder, MCAP log) plans its sequences: name, metadata, frame count and a
   ``source_key`` fingerprinting the input and the options that shape the output.
2. Each sequence is cut into chunks of ``frames_per_shard`` frames; a worker reads, decodes and
   encodes one chunk and writes it as a shard (temporary name, fsync, rename). Chunks of one
   long log spread over every worker. Workers are local processes, or Ray tasks (``--ray``).
3. When every chunk of a sequence is on disk, its index sidecar is written and the manifest is
   committed with both.

The store is a local folder or a URI (``s3://bucket/store``, ``core.store.location``). On
object storage each worker uploads its own shards (staged on its own disk), and a Ray task
receives its chunk's input bytes with it (read by the driver), so Ray tasks on other nodes need
no shared filesystem, for the source or the store; the driver writes the indexes and the
manifest.

Resumable: the plan of each unfinished sequence is kept in ``STORE/.ingest/NAME.json``. A rerun
with the same ``source_key`` reuses every shard already renamed into place (its checksum is
recomputed from the file) and writes only the missing ones, so an interrupted ingest ends with
the same content as an uninterrupted one. A sequence already committed with the same key is
skipped and said so; with another key it is refused unless ``overwrite``.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Protocol

import pyarrow as pa
from tqdm import tqdm

from core.errors import StoreError
from core.store import SequenceMeta, ShardInfo
from core.store.format import SHARD_DIR, SHARD_TEMPLATE
from core.store.location import Location
from core.store.writer import (
    DEFAULT_FRAMES_PER_SHARD,
    check_sequence_name,
    commit_sequences,
    finish_shard,
    load_existing,
    shard_info_from_file,
    write_index,
    write_indexed_shard,
)
from ingest.errors import IngestError

PLAN_DIR = ".ingest"

# What a worker returns for a chunk: the shard's manifest entry and its index rows.
Written = tuple[ShardInfo, "pa.Table"]


@dataclass(frozen=True)
class SequencePlan:
    """One sequence a source will write: ``num_frames`` source frames, indices 0..N-1."""

    name: str
    meta: SequenceMeta
    num_frames: int
    source_key: str
    frames_with_poses: int = 0
    notes: tuple[str, ...] = ()  # what the report should say about this sequence


class Source(Protocol):
    """What the engine needs of a source. Must pickle: workers receive it."""

    def plan(self) -> list[SequencePlan]: ...

    def read_chunk(self, sequence: str, first: int, last: int) -> dict[str, list]:
        """Rows (write_shard's columns) for source frames first..last inclusive."""
        ...

    def job(self, sequence: str, first: int, last: int, carry: bool = False) -> Source:
        """The source a worker receives for one chunk: itself, or a part of it holding only
        what that chunk needs (so that sending each chunk costs O(chunk), not O(sequence)).
        ``carry``: the job holds the chunk's input bytes too, read here, for a worker on
        another machine that cannot see the source's files (a Ray task)."""
        ...


@dataclass(frozen=True)
class Chunk:
    sequence: str
    first: int
    last: int

    @property
    def path(self) -> str:
        return SHARD_TEMPLATE.format(sequence=self.sequence, first=self.first, last=self.last)


@dataclass
class IngestReport:
    """What an ingest did: frames written per sequence, shards reused, sequences skipped."""

    store: str
    frames: dict[str, int] = field(default_factory=dict)
    with_poses: dict[str, int] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    shards_written: int = 0
    shards_reused: int = 0
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def total_frames(self) -> int:
        return sum(self.frames.values())

    def summary(self) -> str:
        lines = []
        if self.frames:
            rate = self.total_frames / self.seconds if self.seconds > 0 else float("nan")
            seqs = ", ".join(
                f"{k} ({n} frames, {self.with_poses.get(k, 0)} with poses)"
                for k, n in self.frames.items()
            )
            reused = (
                f", {self.shards_reused} shard(s) reused from an interrupted run"
                if self.shards_reused
                else ""
            )
            lines.append(
                f"wrote {self.total_frames} frames of {len(self.frames)} sequence(s) to "
                f"{self.store} in {self.seconds:.1f} s ({rate:.0f} frames/s){reused}: {seqs}"
            )
        if self.skipped:
            lines.append(
                f"already ingested, nothing to do: {', '.join(self.skipped)} "
                "(same source and options; --overwrite to redo)"
            )
        return "\n".join(lines + self.notes)


def chunks_of(plan: SequencePlan, frames_per_shard: int) -> list[Chunk]:
    return [
        Chunk(plan.name, a, min(a + frames_per_shard, plan.num_frames) - 1)
        for a in range(0, plan.num_frames, frames_per_shard)
    ]


def _read(source: Source, chunk: Chunk) -> tuple[dict, list[str]]:
    """A chunk's rows, and the notes of what a salvaging source skipped (for the report)."""
    rows = source.read_chunk(chunk.sequence, chunk.first, chunk.last)
    return rows, rows.pop("notes", [])


def _write(root: str, chunk: Chunk, rows: dict) -> Written | None:
    """The chunk's shard, unfinished (temporary name, no fsync: the engine waits for the disk
    on its own thread), with its index rows; None when every frame of the chunk was lost (the
    notes say why)."""
    if not rows["frame"]:
        return None
    return write_indexed_shard(
        root, chunk.sequence, rows, span=(chunk.first, chunk.last), finish=False
    )


def _storage_env() -> dict[str, str]:
    """The variables that say how to reach object storage, as this process has them now."""
    return {k: v for k, v in os.environ.items() if k.startswith(_FORWARDED_ENV)}


def _run_chunk(
    source: Source, root: str, chunk: Chunk, env: dict[str, str] | None = None
) -> tuple[Written | None, list[str]]:
    """One chunk on a worker process or Ray task: read, then write. ``env``: the driver's
    object-storage variables at submission. A forkserver's workers carry the environment the
    server started with, which in a long-lived process (a notebook, a test session) may predate
    the endpoint and credentials."""
    if env:
        os.environ.update(env)
    rows, notes = _read(source, chunk)
    return _write(root, chunk, rows), notes


def _inline(source: Source, root: str, chunks: list[Chunk]):
    """One worker, in this process: decode on this thread while one thread builds and writes
    the previous shard (Arrow building, hashing and file writes release the GIL)."""
    with ThreadPoolExecutor(1, thread_name_prefix="shard-writer") as writer:
        pending: deque = deque()
        for c in chunks:
            rows, notes = _read(source, c)
            pending.append((c, writer.submit(_write, root, c, rows), notes))
            while len(pending) > 1:
                done, f, n = pending.popleft()
                yield done, (f.result(), n)
        while pending:
            done, f, n = pending.popleft()
            yield done, (f.result(), n)


def _bounded(chunks: list[Chunk], submit, next_done, limit: int):
    """Keep at most ``limit`` chunks in flight (bounded memory); yield (chunk, result) as each
    finishes. ``next_done(running)`` waits for one handle of ``running`` -> (handle, result)."""
    todo = iter(chunks)
    running = {}
    for c in todo:
        running[submit(c)] = c
        if len(running) >= limit:
            break
    while running:
        handle, result = next_done(running)
        yield running.pop(handle), result
        nxt = next(todo, None)
        if nxt is not None:
            running[submit(nxt)] = nxt


def _init_worker() -> None:
    # One process per core already: OpenCV's own thread pool would only oversubscribe them.
    import cv2
    import pyarrow as pa

    cv2.setNumThreads(1)
    # pyarrow imports pandas (when installed) the first time it converts a Python list:
    # 0.4 s, paid here while the parent still plans rather than inside the first shard.
    pa.array([0])


def _worker_context():
    """forkserver: workers start clean, without the parent's threads and open files; the server
    imports the sources once, so each worker forks ready to decode (0.7 s to start here).

    Not fork, though it starts in milliseconds: a child forked from a parent that had already
    written shards hung inside pyarrow (a native lock held at fork time), measured here."""
    ctx = get_context("forkserver")
    ctx.set_forkserver_preload(["ingest.from_kitti", "ingest.from_mcap"])
    return ctx


class _LocalPool:
    """Chunks on local worker processes; at most 2 per worker in flight (bounded memory)."""

    def __init__(self, workers: int):
        self.workers = workers
        self.pool = None
        if workers > 1:
            self.pool = ProcessPoolExecutor(
                workers, mp_context=_worker_context(), initializer=_init_worker
            )
            for _ in range(workers):
                self.pool.submit(int)  # no-op: makes the pool fork its workers now

    def map(
        self, source: Source, root: str, chunks: list[Chunk]
    ) -> Iterator[tuple[Chunk, tuple[ShardInfo | None, list[str]]]]:
        if self.pool is None:
            yield from _inline(source, root, chunks)
            return

        def next_done(running):
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            fut = next(iter(done))
            return fut, fut.result()

        yield from _bounded(
            chunks,
            lambda c: self.pool.submit(
                _run_chunk, source.job(c.sequence, c.first, c.last), root, c, _storage_env()
            ),
            next_done,
            2 * self.workers,
        )

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)


# Environment the Ray tasks need to reach object storage as the driver does.
_FORWARDED_ENV = ("AWS_",)


class _RayPool:
    """The same chunks as Ray tasks on a cluster (``ray.init(address)``)."""

    def __init__(self, address: str, workers: int, loc: Location):
        import ray

        self.ray = ray
        if not ray.is_initialized():
            # The tasks upload to object storage from their own nodes: they get the driver's
            # endpoint and credentials (a cluster's own, e.g. an IAM role, work as well).
            env = _storage_env()
            ray.init(
                address=address,
                log_to_driver=False,
                configure_logging=False,
                runtime_env={"env_vars": env} if env else None,
            )
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        if len(nodes) > 1 and loc.local and not loc.uri.startswith("file://"):
            raise IngestError(
                f"--out {loc.uri} is a local folder, but the Ray cluster has {len(nodes)} "
                "nodes: tasks on the other nodes would write shards onto their own disks. Give "
                "--out an object-storage URI (s3://bucket/store), or, for a filesystem mounted "
                "at the same path on every node, a file:// URI (file:///mnt/shared/store)"
            )
        self.task = ray.remote(num_cpus=1)(_run_chunk)
        self.limit = 2 * max(workers, int(ray.cluster_resources().get("CPU", 1)))

    def map(
        self, source: Source, root: str, chunks: list[Chunk]
    ) -> Iterator[tuple[Chunk, tuple[ShardInfo | None, list[str]]]]:
        ray = self.ray

        def next_done(running):
            (ref,), _ = ray.wait(list(running), num_returns=1)
            return ref, ray.get(ref)

        env = _storage_env()

        def submit(c: Chunk):
            # The source's bytes travel with the task (Ray's object store): no node but this
            # one needs to see the KITTI folder or the MCAP log.
            job = source.job(c.sequence, c.first, c.last, carry=True)
            return self.task.remote(job, root, c, env)

        yield from _bounded(chunks, submit, next_done, self.limit)

    def close(self) -> None:
        pass


def run_ingest(
    source: Source,
    out: str | Path,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    frames_per_shard: int = DEFAULT_FRAMES_PER_SHARD,
    overwrite: bool = False,
    progress: bool = True,
    desc: str = "ingest",
    on_sequence_done: Callable[[SequencePlan], None] | None = None,
) -> IngestReport:
    """Plan, write every missing shard, commit each sequence; see the module docstring."""
    if frames_per_shard < 1:
        raise IngestError(f"--frames-per-shard must be >= 1, got {frames_per_shard}")
    root = Location.of(out)
    report = IngestReport(store=str(root))
    t0 = time.perf_counter()
    workers = workers or os.cpu_count() or 1
    # Started first: worker processes come up while the source plans (scans) its input.
    pool = _RayPool(ray_address, workers, root) if ray_address else _LocalPool(workers)
    try:
        plans = source.plan()  # validates the whole input before anything is written
        for plan in plans:  # any source (a bench, an API caller): no name leaves the store
            check_sequence_name(plan.name)
        root.ensure_root()  # only now: input refused by the plan leaves no folder behind
        existing = load_existing(root)
        todo = []
        for plan in plans:
            old = existing.sequences.get(plan.name)
            if old is not None and not overwrite:
                if old.extra.get("source_key") == plan.source_key:
                    report.skipped.append(plan.name)
                    continue
                raise StoreError(
                    f"{root}: the store already holds sequence {plan.name} from another source "
                    "or with other options; choose another --sequence name or pass --overwrite"
                )
            todo.append(plan)
        total = sum(p.num_frames for p in todo)
        with tqdm(total=total, unit="frame", desc=desc, disable=None if progress else True) as bar:
            _ingest_sequences(
                source, root, todo, frames_per_shard, pool, bar, report, on_sequence_done
            )
    finally:
        pool.close()
    remove_plan_dir_if_empty(root)
    report.seconds = time.perf_counter() - t0
    return report


PLAN_FIELDS = {"source_key": str, "frames_per_shard": int, "num_frames": int}
"""A plan file's fields (``STORE/.ingest/NAME.json``) and their types."""


def _prepare(root: Location, plan: SequencePlan, fps: int, notes: list[str]) -> bool:
    """Write the sequence's plan file; True when an interrupted run's shards can be reused.

    A plan file that is not one an ingest wrote (not JSON, cut short, other fields) is no
    resume state: the sequence starts afresh, as for a plan of another source or other
    options, its unlisted shards written again, and ``notes`` (the report) says so, naming the
    file. Nothing is lost: every shard is made again from the source."""
    plan_rel = f"{PLAN_DIR}/{plan.name}.json"
    record = {"source_key": plan.source_key, "frames_per_shard": fps, "num_frames": plan.num_frames}
    old = root.read_bytes(plan_rel)
    if old is not None:
        state, damage = _plan_state(old)
        if state == record:
            return True
        if damage:
            notes.append(
                f"{_named(root, plan_rel)}: {damage}: not a resume state this ingest wrote, so "
                f"sequence {plan.name} was ingested afresh (no shard of an earlier run reused)"
            )
    # Shards in this folder belong to no manifest (or to the sequence being replaced, which
    # stays listed until its commit, so the old store stays readable meanwhile).
    listed = {s.path for s in load_existing(root).shards if s.sequence == plan.name}
    for rel in root.list(f"{SHARD_DIR}/{plan.name}"):
        if rel not in listed:
            root.delete(rel)
    try:
        root.put_bytes(plan_rel, json.dumps(record).encode())
    except OSError as exc:
        if not root.local:
            raise  # object storage: its own errors say what failed
        raise IngestError(
            f"{_named(root, plan_rel)}: cannot write the resume state ({exc.strerror or exc}); "
            "remove whatever is in its place (a folder?) and rerun"
        ) from None
    return False


def _named(root: Location, rel: str) -> str:
    """``rel`` of the store as messages name it (its URI's query left out)."""
    return f"{str(root).partition('?')[0].rstrip('/')}/{rel}"


def _plan_state(data: bytes) -> tuple[dict | None, str | None]:
    """(the plan a plan file holds, None) or (None, what is wrong with it: damage)."""
    try:
        state = json.loads(data)
    except ValueError as exc:  # UnicodeDecodeError included: binary bytes
        return None, f"not JSON ({exc}; {len(data)} bytes: damaged or cut short)"
    if not isinstance(state, dict):
        return None, f"a JSON {type(state).__name__}, not an object"
    if set(state) != set(PLAN_FIELDS):
        return None, f"fields {sorted(state)}, expected {sorted(PLAN_FIELDS)}"
    for key, kind in PLAN_FIELDS.items():
        if not isinstance(state[key], kind) or isinstance(state[key], bool):
            return None, f"{key!r} is {repr(state[key])[:40]}, expected {kind.__name__}"
    return state, None


def _ingest_sequences(source, root: Location, plans, fps: int, pool, bar, report, on_done) -> None:
    """All sequences' missing chunks go through one pool (so short sequences and the tail of
    a long one keep every worker busy); each sequence is committed when its last chunk lands."""
    chunks = {p.name: chunks_of(p, fps) for p in plans}
    shards: dict[str, dict[Chunk, Written]] = {p.name: {} for p in plans}
    outstanding = {p.name: 0 for p in plans}
    missing = []
    for plan in plans:
        reusable = _prepare(root, plan, fps, report.notes)
        present = root.list(f"{SHARD_DIR}/{plan.name}") if reusable else {}
        for c in chunks[plan.name]:
            info = _reusable_shard(root, c, plan.name) if c.path in present else None
            if info is not None:
                shards[plan.name][c] = info
                report.shards_reused += 1
                bar.update(c.last - c.first + 1)
            else:
                missing.append(c)
                outstanding[plan.name] += 1
    by_name = {p.name: p for p in plans}
    for plan in plans:
        if outstanding[plan.name] == 0:
            _commit(root, plan, chunks[plan.name], shards[plan.name], report, on_done)
    with ThreadPoolExecutor(1, thread_name_prefix="fsync") as finisher:
        finishing: dict[str, list] = {p.name: [] for p in plans}
        for c, (written, notes) in pool.map(source, root.absolute, missing):
            report.notes += notes
            if written is not None:
                finishing[c.sequence].append(finisher.submit(finish_shard, root, written[0]))
                shards[c.sequence][c] = written
                report.shards_written += 1
            bar.update(c.last - c.first + 1)
            outstanding[c.sequence] -= 1
            if outstanding[c.sequence] == 0:
                for f in finishing[c.sequence]:
                    f.result()  # every shard durable and renamed before the manifest lists it
                plan = by_name[c.sequence]
                _commit(root, plan, chunks[plan.name], shards[plan.name], report, on_done)


def _commit(root: Location, plan: SequencePlan, chunks, shards, report, on_done) -> None:
    if not shards:
        raise IngestError(f"sequence {plan.name}: no frame could be read; nothing was written")
    ordered = [shards[c][0] for c in chunks if c in shards]
    index = write_index(root, plan.name, [shards[c][1] for c in chunks if c in shards])
    meta = plan.meta
    meta.extra = {**meta.extra, "source_key": plan.source_key}
    manifest = commit_sequences(root, {plan.name: meta}, ordered, {plan.name: index})
    root.delete(f"{PLAN_DIR}/{plan.name}.json")
    # Files of a replaced sequence that the new manifest no longer lists.
    listed = {s.path for s in manifest.shards}
    for rel in root.list(f"{SHARD_DIR}/{plan.name}"):
        if rel not in listed:
            root.delete(rel)
    report.frames[plan.name] = sum(s.num_rows for s in ordered)
    report.with_poses[plan.name] = plan.frames_with_poses
    report.notes += plan.notes
    if on_done:
        on_done(plan)


def _reusable_shard(root: Location, chunk: Chunk, sequence: str) -> Written | None:
    """A shard an interrupted run finished (renamed into place, or uploaded whole), or None to
    write it again."""
    try:
        return shard_info_from_file(root, chunk.path, sequence)
    except (OSError, ValueError):  # pa.ArrowInvalid is a ValueError: a damaged file is redone
        return None


def remove_plan_dir_if_empty(root: Location | Path) -> None:
    if isinstance(root, Location):
        if not root.local:
            # pyarrow leaves a folder marker object when the last plan file goes
            if not root.list(PLAN_DIR):
                root.delete_dir(PLAN_DIR)
            return
        root = root.local_path()
    d = Path(root) / PLAN_DIR
    if d.is_dir() and not any(d.iterdir()):
        shutil.rmtree(d, ignore_errors=True)
