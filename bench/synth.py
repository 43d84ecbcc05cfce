"""Rendering the synthetic world: this tree's ``ingest synth`` against an earlier revision's.

The baseline is the code as it was before the rendering speed-ups (``--baseline``, a git
revision, default 891c78b), extracted with ``git archive`` under bench-out/ and run from there
with the same interpreter. Both sides run the same command lines in the same world family,
rounds alternating. 891c78b knows one world, the original unrandomised one, and no ``--world``
option; this tree's default is the randomised ``train`` family, so this tree runs with
``--world classic`` (``--world``, default classic; a baseline revision that has the option gets
it too). Comparing this tree's randomised world against the baseline's classic one would time
other work and could never be byte-identical.

* **stage**: the render stage of ``make demo`` (24 KITTI sequences x 160 frames, one of 400,
  two MCAP logs x 800; 320x96; ``--workers 2`` each), wall seconds and frames/s;
* **frame**: one process rendering one 160-frame sequence of the classic world (``World.build``
  without a look, on both sides), ms per frame (the renderer alone: what vectorising gained,
  without the scheduling).

Both sides' outputs are compared: the speed-ups are meant to leave every frame as it was. A
file both sides write is compared byte for byte (PNG, poses, times, calibration), an MCAP log
message by message (topic, schema, times, payload: every image, pose and calibration). What
only this tree writes is listed, not compared: each sequence's ``meta.json`` and the logs'
``sequence`` metadata record (the world family and seed, added with the world families). A
file only the baseline writes counts as differing.

Targets: the stage at least 2x the baseline's frames/s; the output identical.

    python bench/synth.py [--rounds 3] [--scale 1.0] [--baseline REV] [--world classic]
"""

from __future__ import annotations

import argparse
import hashlib
import subprocess
import sys
import time
from pathlib import Path

from common import OUT, ROOT, median, save_summary, table

CLI = "import sys; from ingest.cli import main; sys.exit(main())"
FRAME = """
import sys, time
from ingest.synth.motion import generate_motion
from ingest.synth.render import Renderer
from ingest.synth.world import World
poses = generate_motion(160, 3, 10.0)
r = Renderer(World.build(poses, 3), 320, 96)
t = time.perf_counter()
for i, p in enumerate(poses):
    r.render(p, frame_index=i)
print((time.perf_counter() - t) / len(poses))
"""


def stage_commands(out: Path, scale: float, world: list[str]) -> tuple[list[list[str]], int]:
    """The demo's render stage as ``ingest synth`` argument lists (``world``: the ``--world``
    arguments, empty for a revision without the option), and its frame count."""
    n = [max(int(round(k * scale)), 2) for k in (160, 400, 800)]
    common = ["--size", "320x96", "--workers", "2", "-q", *world]
    cmds = [
        ["synth", "--out", str(out / "kitti"), "--sequences", "24", "--frames", str(n[0]),
         "--seed", "0", *common],
        ["synth", "--out", str(out / "kitti"), "--sequences", "1", "--frames", str(n[1]),
         "--seed", "24", "--first-name", "24", *common],
        ["synth", "--out", str(out / "logs"), "--format", "mcap", "--sequences", "2",
         "--frames", str(n[2]), "--seed", "50", "--first-name", "50", *common],
    ]  # fmt: skip
    return cmds, 24 * n[0] + n[1] + 2 * n[2]


def baseline_tree(rev: str) -> Path:
    """The project's files at ``rev`` under bench-out/ (extracted once)."""
    tree = OUT / f"synth_base_{rev}"
    if not (tree / ".complete").exists():
        tree.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(
            ["git", "-C", str(ROOT), "archive", rev], check=True, capture_output=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
        (tree / ".complete").touch()
    return tree


def knows_world(tree: Path) -> bool:
    """Whether ``ingest synth`` of ``tree`` has ``--world`` (world families); before it, the
    one world it renders is what ``--world classic`` renders now."""
    return '"--world"' in (tree / "ingest" / "cli.py").read_text()


def world_args(tree: Path, world: str) -> list[str]:
    """``ingest synth`` arguments rendering ``world`` in ``tree`` (checked: a tree without
    world families renders the classic world only)."""
    if knows_world(tree):
        return ["--world", world]
    if world != "classic":
        raise SystemExit(
            f"{tree} renders only the classic world (no --world option): compare --world "
            "classic, or choose a --baseline revision with world families"
        )
    return []


def run_stage(tree: Path, out: Path, scale: float, world: list[str]) -> tuple[float, int]:
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    cmds, frames = stage_commands(out, scale, world)
    t0 = time.perf_counter()
    for args in cmds:
        subprocess.run(
            [sys.executable, "-c", CLI, *args], cwd=tree, check=True, stdout=subprocess.DEVNULL
        )
    return time.perf_counter() - t0, frames


def frame_ms(tree: Path) -> float:
    out = subprocess.run(
        [sys.executable, "-c", FRAME], cwd=tree, check=True, capture_output=True, text=True
    )
    return float(out.stdout.split()[-1]) * 1e3


def digest(root: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under ``root``; an MCAP log's of its messages."""
    return {
        str(p.relative_to(root)): mcap_digest(p) if p.suffix == ".mcap" else file_digest(p)
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def mcap_digest(path: Path) -> str:
    """sha256 over an MCAP log's messages in order: channel topic and encoding, schema name and
    text, log and publish times, payload. Metadata records and the file's layout (chunking,
    index offsets) are left out: the frames and poses are what must not change."""
    from mcap.reader import make_reader

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            for part in (channel.topic, channel.message_encoding, schema.name if schema else ""):
                h.update(part.encode() + b"\0")
            h.update(schema.data if schema else b"")
            h.update(f"{msg.log_time} {msg.publish_time} {len(msg.data)}".encode())
            h.update(msg.data)
    return h.hexdigest()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--scale", type=float, default=1.0, help="frames per sequence x this")
    p.add_argument("--baseline", default="891c78b", help="git revision to compare against")
    p.add_argument(
        "--world",
        default="classic",
        choices=["classic", "train", "heldout"],
        help="the world family both sides render (default classic: the baseline's only one)",
    )
    a = p.parse_args()
    trees = {"baseline": baseline_tree(a.baseline), "this tree": ROOT}
    worlds = {k: world_args(t, a.world) for k, t in trees.items()}
    print(f"world: {a.world} on both sides (" + "; ".join(
        f"{k}: {' '.join(v) if v else 'no --world option, its only world'}"
        for k, v in worlds.items()) + ")")  # fmt: skip
    stage: dict[str, list[float]] = {k: [] for k in trees}
    frame: dict[str, list[float]] = {k: [] for k in trees}
    frames = 0
    for r in range(a.rounds):
        for name in trees if r % 2 == 0 else reversed(list(trees)):
            out = OUT / f"synth_{name.replace(' ', '_')}"
            dt, frames = run_stage(trees[name], out, a.scale, worlds[name])
            stage[name].append(dt)
            frame[name].append(frame_ms(trees[name]))
        print(f"  round {r + 1}/{a.rounds}: " + ", ".join(
            f"{k} {frames / v[-1]:.1f} frames/s, {frame[k][-1]:.1f} ms/frame"
            for k, v in stage.items()))  # fmt: skip
    base, new = (digest(OUT / f"synth_{k}") for k in ("baseline", "this_tree"))
    differ = sorted(k for k in base if base[k] != new.get(k))
    added = sorted(new.keys() - base.keys())
    rows = [["tree", "stage s", "frames/s", "ms/frame (1 process)"]]
    for k in trees:
        rows.append([k, f"{median(stage[k]):.1f}", f"{frames / median(stage[k]):.1f}",
                     f"{median(frame[k]):.2f}"])  # fmt: skip
    print()
    print(table(rows))
    print(f"\n{frames} frames at 320x96 per stage, world {a.world} on both sides; medians of "
          f"{a.rounds} round(s); baseline {a.baseline} from {trees['baseline']}")  # fmt: skip
    print(f"files: {len(base)} the baseline writes, {len(differ)} of them differ in this tree"
          + (f" (first: {', '.join(differ[:5])})" if differ else "")
          + f"; {len(added)} only this tree writes, not compared"
          + (f" ({', '.join(sorted({Path(k).name for k in added}))})" if added else ""))  # fmt: skip
    speed = median(stage["baseline"]) / median(stage["this tree"])
    per_frame = median(frame["baseline"]) / median(frame["this tree"])
    summary = [
        f"bench: synth_frame_speedup ratio={per_frame:.2f} target=1.00 "
        f"{'pass' if per_frame >= 1.0 else 'FAIL'}",
        f"bench: synth_output_identical ratio={int(not differ)} target=1 "
        f"{'pass' if not differ else 'FAIL'}",
        f"bench: synth_stage_speedup ratio={speed:.2f} target=2.00 "
        f"{'pass' if speed >= 2.0 else 'FAIL'}",
    ]
    full = a.scale == 1.0 and a.world == "classic" and a.baseline == "891c78b"
    save_summary("synth" if full else "synth_partial", summary)


if __name__ == "__main__":
    main()
