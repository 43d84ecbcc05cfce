"""The fault sweep: commands killed with SIGKILL at random points, then run again.

For each command, an uninterrupted run gives the reference content; then, per trial, the
command is started afresh on its own copy, SIGKILLed (with its worker processes) at the first
sign of writing after a random time between the reference's first written file and its end
(seeded: the same points every run), checked for anything half-written that looks complete,
and run again to the end; the rerun's content must equal the reference's.

Each trial records whether the kill landed while the command was writing: a temporary file
not yet renamed (``*.tmp``, a SQLite ``-journal``, anything in the command's own TMPDIR) or a
file that grew in the last poll before the kill. A command with fewer than half its kills
mid-write fails the test: a sweep whose kills all arrive after the work is done proves
nothing.

Content: ingest = the manifest's shard list (paths, sizes, sha256, row CRCs) and sequences;
training = every tensor of the last checkpoint; evaluate serve = the eval database's rows;
deploy infer = the output files' bytes. Two more trials cut object storage instead: a 15 s
outage of the S3 endpoint (a loopback proxy in front of the test server) while ``ingest
kitti`` writes to ``s3://`` and while a ``--local`` training run checkpoints to ``s3://``.

``FAULT_TABLE=docs/reliability.md pytest tests/test_faults.py`` rewrites the sweep's table
and its summary sentence there (between the ``fault-sweep`` markers) from the recorded counts.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from factories import make_images, make_kitti, make_poses, make_store
from trainer_setup import tiny_config

from core.store import ClipStore
from trainer import checkpoint as ckpt
from trainer.config import save_config

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
TRIALS = 5
RESULTS: list[dict] = []
OUTAGES: list[dict] = []


TMPDIR = "$TMPDIR"  # how the command's own TMPDIR appears in a listing of its folder
_TMPDIRS: dict[Path, Path] = {}  # command folder -> its TMPDIR (short: it may hold sockets)


def _tmpdir(cwd: Path) -> Path:
    if cwd not in _TMPDIRS:
        _TMPDIRS[cwd] = Path(tempfile.mkdtemp(prefix="fault-"))
    return _TMPDIRS[cwd]


def _start(args: list[str], cwd: Path, env: dict | None = None) -> subprocess.Popen:
    """``python -m ...args`` in ``cwd``, in a session of its own (killed as a group), with a
    TMPDIR of its own that the listings of ``cwd`` include: its staging files are seen."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": str(_tmpdir(cwd)), **(env or {})}
    return subprocess.Popen(
        [sys.executable, "-m", *args], cwd=cwd, env=env,
        start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip


def _camera_log(path: Path, n: int, size: int | tuple[int, int], seed: int, **kw) -> None:
    """An MCAP camera log of ``n`` random frames with poses at 10 Hz."""
    from ingest.mcap.writer import write_camera_log

    w, h = (size, size) if isinstance(size, int) else size
    stamps = 1_700_000_000_000_000_000 + np.arange(n) * 100_000_000
    write_camera_log(path, make_images(n, w, h, seed=seed), stamps,
                     poses=make_poses(n, seed=seed), **kw)  # fmt: skip


def _run(args: list[str], cwd: Path) -> None:
    """Run ``python -m ...args`` to its end; it must succeed."""
    p = _start(args, cwd)
    _, err = p.communicate(timeout=600)
    assert p.returncode == 0, err.decode()[-2000:]


def _in_flight(files: dict[str, int]) -> list[str]:
    """Files that say a write is under way: staged beside their final name, in the command's
    TMPDIR, or a SQLite rollback journal (a transaction not yet committed)."""
    return [
        f for f in files
        if f.startswith(TMPDIR + os.sep) or ".tmp" in f or f.endswith("-journal")
        or any(part.startswith("ckpt-") for part in f.split(os.sep))  # a checkpoint staged
    ]  # fmt: skip


def _writes(before: dict[str, int], now: dict[str, int], staged: bool) -> bool:
    """Whether a poll sees a write begin: a staged file where the poll before saw none (when
    the command stages its writes), else a file that grew."""
    if staged:  # nothing staged, then something: a staged write begins
        return bool(_in_flight(now)) and not _in_flight(before)
    return bool(_grew(before, now))


def _watch(
    args: list[str],
    cwd: Path,
    staged: bool | None = None,
    kill_at: int = 0,
    in_progress=None,
    skip: tuple[str, ...] = (),
) -> dict:
    """Run the command, polling its files every ~ms and counting the writes it begins (see
    :func:`_writes`; ``staged`` None: the reference run, which also finds out whether the
    command stages its writes). With ``kill_at`` = k, SIGKILL it (and its worker processes,
    as an OOM kill or a lost node takes them) the moment its k-th write begins. Counting
    writes, not seconds, puts the kill at the same point of the work on a fast machine and a
    loaded one. Returns what happened: writes seen, killed, and whether at the kill a write
    was under way (a staged file not yet renamed, see :func:`_in_flight`, a file growing
    across the kill, or ``in_progress(cwd)``: a unit of work begun and not finished, as a
    database row says). ``skip``: top-level folders of ``cwd`` that are inputs only (not
    listed: a poll that stats every input frame is a slow poll)."""
    p = _start(args, cwd)
    t0 = time.perf_counter()
    before = _files(cwd, skip)
    counts = {True: 0, False: 0}  # writes begun, counted as staged files / as growth
    while p.poll() is None:
        now = _files(cwd, skip)
        for kind in (True, False):
            counts[kind] += _writes(before, now, kind)
        writes = counts[bool(staged)]
        # A command whose work is database transactions: from the k-th write on, the first
        # poll that finds a unit of work open (a claimed checkpoint), not a WAL page written.
        if kill_at and writes >= kill_at and (in_progress is None or in_progress(cwd)):
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()  # no orphan writes on beside the rerun
            left = _files(cwd, skip)
            mid = bool(_in_flight(left) or _grew(now, left) or (in_progress and in_progress(cwd)))
            return {"writes": writes, "killed": True, "mid_write": mid}
        before = now
        time.sleep(0.001)
    _, err = p.communicate()
    assert kill_at or p.returncode == 0, err.decode()[-2000:]
    staged = bool(counts[True]) if staged is None else staged  # the reference: it stages?
    return {"writes": counts[staged], "killed": False, "mid_write": False, "staged": staged,
            "wall": time.perf_counter() - t0}  # fmt: skip


def _grew(before: dict[str, int], now: dict[str, int]) -> list[str]:
    """Files of ``before`` whose size changed: appended to, or rewritten in place."""
    return [f for f, size in now.items() if f in before and size != before[f]]


def sweep(
    name: str,
    setup,
    command,
    content,
    looks_complete_ok,
    seed: int,
    in_progress=None,
    skip: tuple[str, ...] = (),
) -> None:
    """``setup(dir)`` prepares inputs in ``dir``; ``command(dir)`` is the argument list;
    ``content(dir)`` what must match; ``looks_complete_ok(dir)`` asserts that whatever a
    killed run left that claims to be complete is (raises otherwise); ``in_progress(dir)``,
    for a command whose writes are database transactions, whether a killed run left work
    begun and not finished; ``skip``: top-level input folders the polls need not list."""
    base = Path(os.environ["FAULT_TMP"]) / name
    shutil.rmtree(base, ignore_errors=True)
    ref = base / "ref"
    setup(ref)
    reference = _watch(command(ref), ref, skip=skip)
    assert reference["writes"], f"{name}: the reference began no write that a poll saw"
    expected = content(ref)
    rng = np.random.default_rng(seed)
    killed = same = mid_write = 0
    for k in range(TRIALS):
        d = base / f"trial{k}"
        setup(d)
        # At the start of one of the reference's writes, drawn at random (seeded) from its
        # first half: a faster run's polls may miss short writes (CI saw a trial end first).
        at = 1 + int(rng.uniform(0, 0.5) * reference["writes"])
        trial = _watch(command(d), d, reference["staged"], at, in_progress, skip)
        killed += trial["killed"]
        mid_write += trial["mid_write"]
        looks_complete_ok(d)
        _run(command(d), d)
        got = content(d)
        same += got == expected
        assert got == expected, f"{name}: trial {k} ({trial}) differs after rerun"
    RESULTS.append({"command": name, "trials": TRIALS, "killed before the end": killed,
                    "killed while writing": mid_write, "identical after rerun": same,
                    "writes the reference began (staged)":
                        f"{reference['writes']} ({'yes' if reference['staged'] else 'no'})",
                    "reference s": f"{reference['wall']:.1f}"})  # fmt: skip
    assert mid_write >= TRIALS / 2, (
        f"{name}: only {mid_write} of {TRIALS} kills landed while the command was writing; "
        "the sweep would pass on kills that come after the work is done"
    )


def _files(d: Path, skip: tuple[str, ...] = ()) -> dict[str, int]:
    """Size of each file under ``d`` and its command's TMPDIR (as ``$TMPDIR/...``), read while
    a command may be writing there: a file or folder renamed or removed between the listing
    and its stat (``log.json.tmp`` -> ``log.json``) is left out (os.walk skips a folder that
    is gone; pathlib's rglob raises). Sockets and multiprocessing's ``pymp-*`` folders are
    not files a command writes."""
    sizes = {}
    for root, prefix in ((d, ""), (_TMPDIRS.get(d), TMPDIR + os.sep)):
        if root is None:
            continue
        for top, dirs, names in os.walk(root):
            dirs[:] = [
                n for n in dirs
                if not n.startswith("pymp-") and not (top == str(d) and n in skip)
            ]  # fmt: skip
            for name in names:
                path = Path(top, name)
                try:
                    st = path.stat()
                except FileNotFoundError:
                    continue
                if stat.S_ISREG(st.st_mode):
                    sizes[prefix + str(path.relative_to(root))] = st.st_size
    return sizes


@pytest.fixture(scope="module", autouse=True)
def fault_tmp(tmp_path_factory):
    os.environ["FAULT_TMP"] = str(tmp_path_factory.mktemp("faults"))
    yield
    for tmp in _TMPDIRS.values():
        shutil.rmtree(tmp, ignore_errors=True)
    out = os.environ.get("FAULT_TABLE")
    if out and RESULTS:
        write_table(Path(out), RESULTS, OUTAGES)


BEGIN, END = "<!-- fault-sweep:begin -->", "<!-- fault-sweep:end -->"


def write_table(path: Path, results: list[dict], outages: list[dict]) -> None:
    """The sweep's tables and summary from the recorded counts, between the markers of
    ``path`` (the whole file when it has none)."""
    lines = []
    for rows in (results, outages):
        if rows:
            keys = list(rows[0])
            lines += ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
            lines += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
            lines.append("")
    trials = sum(r["trials"] for r in results)
    killed = sum(r["killed before the end"] for r in results)
    mid = sum(r["killed while writing"] for r in results)
    same = sum(r["identical after rerun"] for r in results)
    lines.append(
        f"Of these {trials} trials, {killed} were killed before the command's end and "
        f"{mid} while it was writing; {same} of {trials} reruns came out identical to the "
        "reference (the test asserts every one, and at least half of each command's kills "
        "mid-write)."
    )
    if outages:
        ok = sum(r["rc"] == 0 and r["no traceback"] == "yes" for r in outages)
        lines.append(
            f"{ok} of {len(outages)} runs rode out their object-storage outage with exit "
            "code 0 and no traceback."
        )
    block = "\n".join(lines) + "\n"
    text = path.read_text() if path.exists() else ""
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        block = f"{head}{BEGIN}\n{block}{END}{rest.split(END, 1)[1]}"
    path.write_text(block)


# --------------------------------------------------------------------------------------------
# Ingest


def _store_content(d: Path) -> dict:
    m = json.loads((d / "store" / "manifest.json").read_text())
    for meta in m["sequences"].values():  # where the source lay (each trial has its own copy)
        meta.pop("source")
        meta["extra"].pop("source_key", None)
    return {"shards": m["shards"], "sequences": m["sequences"]}


def _store_whole_if_listed(d: Path) -> None:
    if (d / "store" / "manifest.json").exists():  # a manifest means complete: verify it all
        ClipStore.open(d / "store", verify=True)


def test_ingest_kitti_killed_at_random_points():
    def setup(d):
        make_kitti(d / "src", {"00": 60, "01": 50}, width=256, height=128)  # ms-long writes

    sweep(
        "ingest kitti",
        setup,
        lambda d: [
            "ingest.cli",
            "kitti",
            str(d / "src"),
            "--out",
            str(d / "store"),
            "-q",
            "--frames-per-shard",
            "8",
            "--workers",
            "1",
        ],  # fmt: skip
        _store_content,
        _store_whole_if_listed,
        seed=1,
        skip=("src",),  # the KITTI folder: 110 input frames
    )


@pytest.mark.parametrize("workers", [1, 2])
def test_ingest_mcap_killed_at_random_points(workers):
    def setup(d):
        d.mkdir(parents=True)
        _camera_log(
            d / "log.mcap", 120, (320, 160), seed=2, chunk_size=300_000
        )  # shards that take ms to write

    sweep(
        f"ingest mcap ({workers} worker{'s' if workers > 1 else ''})",
        setup,
        lambda d: [
            "ingest.cli",
            "mcap",
            str(d / "log.mcap"),
            "--out",
            str(d / "store"),
            "-q",
            "--frames-per-shard",
            "8",
            "--workers",
            str(workers),
        ],  # fmt: skip
        _store_content,
        _store_whole_if_listed,
        seed=2 + workers,
    )


# --------------------------------------------------------------------------------------------
# Training (the driver: --local, one process), the eval service, inference


def _training_setup(d: Path) -> None:
    store = make_store(d / "store", {"a": 40, "b": 40, "v": 60}, width=72, height=72, moving=True)
    cfg = tiny_config(store, d / "run", "epochs=4", "seed=3")
    save_config(cfg, d / "train.toml")


def _last_weights(d: Path) -> dict:
    last = ckpt.listed(d / "run")[0]
    state = ckpt.load(last)
    return {"epoch": state["epoch"],
            "model": {k: v.numpy().tobytes() for k, v in state["model"].items()}}  # fmt: skip


def _checkpoints_whole(d: Path) -> None:
    for c in ckpt.listed(d / "run") if (d / "run").exists() else []:
        try:
            ckpt.read_meta(c)
        except ckpt.CheckpointError:
            continue  # no meta.json: visibly incomplete, every reader skips it
        ckpt.load(c)  # meta.json present: the checkpoint must be whole


def test_training_driver_killed_at_random_points():
    sweep(
        "train --local (the driver)",
        _training_setup,
        lambda d: ["trainer.main", "--config", str(d / "train.toml"), "--local", "-q"],
        _last_weights,
        _checkpoints_whole,
        seed=7,
        skip=("store",),  # the input store
    )


def _trained(d: Path) -> None:
    """A finished tiny run (trained once, copied for every trial: only the service is cut)."""
    src = Path(os.environ["FAULT_TMP"]) / "trained"
    if not (src / "run").exists():
        _training_setup(src)
        _run(["trainer.main", "--config", str(src / "train.toml"), "--local", "-q"], src)
    shutil.copytree(src, d)


def _db_rows(d: Path) -> dict:
    con = sqlite3.connect(d / "eval.sqlite")
    try:
        scores = con.execute(
            "SELECT epoch, sha256, sequence, t_rel, r_rel, ate, segments FROM scores ORDER BY "
            "epoch, sequence"
        ).fetchall()
        status = con.execute("SELECT epoch, status FROM checkpoints ORDER BY epoch").fetchall()
    finally:
        con.close()
    return {"scores": scores, "status": status}


def _db_consistent(d: Path) -> None:
    if not (d / "eval.sqlite").exists():
        return
    con = sqlite3.connect(d / "eval.sqlite")
    tables = {name for (name,) in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    con.close()
    if not tables:  # killed between creating the file and its schema: it claims nothing
        return
    assert tables >= {"checkpoints", "scores"}, f"half a schema: {sorted(tables)}"
    rows = _db_rows(d)  # a 'done' checkpoint has its scores (one transaction)
    done = {e for e, s in rows["status"] if s == "done"}
    assert done <= {e for e, *_ in rows["scores"]}


def _claim_open(d: Path) -> bool:
    """A checkpoint claimed and not yet scored: the service was killed inside its work (its
    claim and its scores are two transactions; a WAL database shows no file being staged)."""
    if not (d / "eval.sqlite").exists():
        return False
    con = sqlite3.connect(f"file:{d / 'eval.sqlite'}?mode=ro", uri=True)
    try:
        return bool(con.execute("SELECT 1 FROM checkpoints WHERE status = 'claimed'").fetchone())
    except sqlite3.OperationalError:  # killed before the schema was in
        return False
    finally:
        con.close()


def test_evaluate_serve_killed_at_random_points():
    sweep(
        "evaluate serve --once",
        _trained,
        lambda d: [
            "deploy.evaluate.cli",
            "serve",
            str(d / "run"),
            "--db",
            str(d / "eval.sqlite"),
            "--once",
        ],  # fmt: skip
        _db_rows,
        _db_consistent,
        seed=11,
        in_progress=_claim_open,
    )


def _package(d: Path) -> None:
    src = Path(os.environ["FAULT_TMP"]) / "package"
    if not (src / "pkg").exists():
        _trained(src / "t")
        last = ckpt.listed(src / "t" / "run")[0]
        _run(["deploy.cli", "export", str(last), "--format", "onnx", "--out", str(src / "pkg")],
             src)  # fmt: skip
        _camera_log(src / "drive.mcap", 150, 72, seed=5)
    d.mkdir(parents=True)
    shutil.copytree(src / "pkg", d / "pkg")
    shutil.copy(src / "drive.mcap", d / "drive.mcap")


def _outputs(d: Path) -> dict:
    out = d / "out"
    files = sorted(p for p in out.iterdir() if p.is_file() and p.name != "summary.json")
    summary = json.loads((out / "summary.json").read_text())
    for key in ("seconds", "frames_per_s", "outputs", "source", "model"):
        summary.pop(key)  # timings and absolute paths differ between runs
    return {"files": {p.name: p.read_bytes() for p in files}, "summary": summary}


def _no_short_outputs(d: Path) -> None:
    out = d / "out"
    for p in [*out.glob("*.txt"), *out.glob("*.tum")] if out.exists() else []:
        assert len(p.read_text().splitlines()) == 150, f"{p} is cut short"  # whole or absent
    for p in out.glob("*.mcap") if out.exists() else []:  # written as .tmp, renamed when whole
        from mcap.reader import make_reader

        with open(p, "rb") as f:
            assert make_reader(f).get_summary() is not None, f"{p} has no summary: cut short"


def test_deploy_infer_killed_at_random_points():
    sweep(
        "deploy infer --mcap-out",
        _package,
        lambda d: [
            "deploy.cli",
            "infer",
            str(d / "pkg"),
            str(d / "drive.mcap"),
            "--out",
            str(d / "out"),
            "--mcap-out",
            "--fov",  # the log has no calibration topic
            "60",
            "-q",
        ],  # fmt: skip
        _outputs,
        _no_short_outputs,
        seed=13,
    )


# --------------------------------------------------------------------------------------------
# Object storage that blinks: the S3 endpoint cut for 15 s while a command writes to it

OUTAGE_S = 15


def _ride_out(args: list[str], cwd: Path, env: dict, proxy, wrote_something) -> dict:
    """Run the command against S3 through ``proxy``; at its first object written, cut the
    proxy for OUTAGE_S seconds. Returns what happened (and the command's stderr)."""
    p = _start(args, cwd, env)
    t0 = time.perf_counter()
    while p.poll() is None and not wrote_something():
        time.sleep(0.02)
    running_at_cut = p.poll() is None
    cut_at = time.perf_counter() - t0
    proxy.cut()
    deadline = time.monotonic() + OUTAGE_S
    while time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.05)
    running_at_restore = p.poll() is None
    proxy.restore()
    _, err = p.communicate(timeout=600)
    return {
        "rc": p.returncode, "stderr": err.decode(), "cut at s": round(cut_at, 1),
        "wall s": round(time.perf_counter() - t0, 1),
        "mid-run": running_at_cut and running_at_restore,
    }  # fmt: skip


def _outage_row(command: str, r: dict, check: str) -> None:
    OUTAGES.append({
        "command, S3 cut for 15 s": command,
        "outage landed mid-run": "yes" if r["mid-run"] else "no",
        "rc": r["rc"], "no traceback": "no" if "Traceback" in r["stderr"] else "yes",
        "afterwards": check, "cut at s / wall s": f"{r['cut at s']} / {r['wall s']}",
    })  # fmt: skip


def _objects(s3, prefix: str) -> list[str]:
    listed = s3.client.list_objects_v2(Bucket=s3.bucket, Prefix=prefix)  # not via the proxy
    return [o["Key"] for o in listed.get("Contents", [])]


def test_ingest_to_s3_rides_out_an_outage(s3, tmp_path):
    from s3_proxy import CuttableProxy

    make_kitti(tmp_path / "src", {"00": 60, "01": 50}, width=96, height=48)
    with CuttableProxy(s3.endpoint) as proxy:
        r = _ride_out(
            ["ingest.cli", "kitti", str(tmp_path / "src"), "--out", s3.uri("store"), "-q",
             "--frames-per-shard", "8", "--workers", "2"],
            tmp_path, {**s3.env, "AWS_ENDPOINT_URL": proxy.endpoint}, proxy,
            lambda: bool(_objects(s3, "store/")),
        )  # fmt: skip
    _outage_row("ingest kitti --out s3://... --workers 2", r, "ClipStore.open(verify=True)")
    assert r["mid-run"], f"the outage did not land while the command ran: {r}"
    assert r["rc"] == 0 and "Traceback" not in r["stderr"], r["stderr"][-3000:]
    assert "object storage not answering" in r["stderr"]  # said it waited, in a line
    store = ClipStore.open(s3.uri("store"), verify=True)  # every shard's sha256
    assert {s: store.num_frames(s) for s in store.sequences} == {"00": 60, "01": 50}


def test_training_to_an_s3_run_dir_rides_out_an_outage(s3, tmp_path):
    from s3_proxy import CuttableProxy

    store = make_store(tmp_path / "store", {"a": 40, "b": 40, "v": 60}, width=72, height=72,
                       moving=True)  # fmt: skip
    save_config(tiny_config(store, s3.uri("run"), "epochs=4", "seed=3"), tmp_path / "t.toml")
    with CuttableProxy(s3.endpoint) as proxy:
        r = _ride_out(
            ["trainer.main", "--config", str(tmp_path / "t.toml"), "--local", "-q"],
            tmp_path, {**s3.env, "AWS_ENDPOINT_URL": proxy.endpoint}, proxy,
            lambda: any(k.endswith("meta.json") for k in _objects(s3, "run/")),
        )  # fmt: skip
    _outage_row("train --local --run-dir s3://...", r, "the last checkpoint loads")
    assert r["mid-run"], f"the outage did not land while the command ran: {r}"
    assert r["rc"] == 0 and "Traceback" not in r["stderr"], r["stderr"][-3000:]
    last = ckpt.listed(s3.uri("run"))[0]
    assert ckpt.load(last)["epoch"] == 3  # the fourth (epochs count from 0): the run finished
