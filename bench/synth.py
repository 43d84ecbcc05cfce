"""Rendering the synthetic world: this tree's ``ingest synth`` against an earlier revision's.

The baseline is the code as it was before the rendering speed-ups (``--baseline``, a git
revision, default 891c78b), extracted with ``git archive`` under bench-out/ and run from there
with the same interpreter. Both sides run the same command lines, rounds alternating:

* **stage**: the render stage of ``make demo`` (24 KITTI sequences x 160 frames, one of 400,
  two MCAP logs x 800; 320x96; ``--workers 2`` each), wall seconds and frames/s;
* **frame**: one process rendering one 160-frame sequence, ms per frame (the renderer alone:
  what vectorising gained, without the scheduling).

Both sides' files are hashed: the speed-ups are meant to leave every PNG and MCAP byte as it
was (the report says which files differ if any).

Targets: the stage at least 2x the baseline's frames/s; the output identical.

    python bench/synth.py [--rounds 3] [--scale 1.0] [--baseline REV]
"""

from __future__ import annotations

import argparse
import hashlib
import subprocess
import sys
import time
from pathlib import Path

from common import OUT, ROOT, median, table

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


def stage_commands(out: Path, scale: float) -> tuple[list[list[str]], int]:
    """The demo's render stage as ``ingest synth`` argument lists, and its frame count."""
    n = [max(int(round(k * scale)), 2) for k in (160, 400, 800)]
    common = ["--size", "320x96", "--workers", "2", "-q"]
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


def run_stage(tree: Path, out: Path, scale: float) -> tuple[float, int]:
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    cmds, frames = stage_commands(out, scale)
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
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--scale", type=float, default=1.0, help="frames per sequence x this")
    p.add_argument("--baseline", default="891c78b", help="git revision to compare against")
    a = p.parse_args()
    trees = {"baseline": baseline_tree(a.baseline), "this tree": ROOT}
    stage: dict[str, list[float]] = {k: [] for k in trees}
    frame: dict[str, list[float]] = {k: [] for k in trees}
    frames = 0
    for r in range(a.rounds):
        for name in trees if r % 2 == 0 else reversed(list(trees)):
            dt, frames = run_stage(trees[name], OUT / f"synth_{name.replace(' ', '_')}", a.scale)
            stage[name].append(dt)
            frame[name].append(frame_ms(trees[name]))
        print(f"  round {r + 1}/{a.rounds}: " + ", ".join(
            f"{k} {frames / v[-1]:.1f} frames/s, {frame[k][-1]:.1f} ms/frame"
            for k, v in stage.items()))  # fmt: skip
    base, new = (digest(OUT / f"synth_{k}") for k in ("baseline", "this_tree"))
    differ = sorted(k for k in base.keys() | new.keys() if base.get(k) != new.get(k))
    rows = [["tree", "stage s", "frames/s", "ms/frame (1 process)"]]
    for k in trees:
        rows.append([k, f"{median(stage[k]):.1f}", f"{frames / median(stage[k]):.1f}",
                     f"{median(frame[k]):.2f}"])  # fmt: skip
    print()
    print(table(rows))
    print(f"\n{frames} frames at 320x96 per stage; medians of {a.rounds} round(s); baseline "
          f"{a.baseline} from {trees['baseline']}")  # fmt: skip
    print(f"files: {len(new)} written, {len(differ)} differ from the baseline's"
          + (f" (first: {', '.join(differ[:5])})" if differ else ""))  # fmt: skip
    speed = median(stage["baseline"]) / median(stage["this tree"])
    per_frame = median(frame["baseline"]) / median(frame["this tree"])
    print(f"bench: synth_frame_speedup ratio={per_frame:.2f} target=1.00 "
          f"{'pass' if per_frame >= 1.0 else 'FAIL'}")  # fmt: skip
    print(f"bench: synth_output_identical ratio={int(not differ)} target=1 "
          f"{'pass' if not differ else 'FAIL'}")  # fmt: skip
    print(f"bench: synth_stage_speedup ratio={speed:.2f} target=2.00 "
          f"{'pass' if speed >= 2.0 else 'FAIL'}")  # fmt: skip


if __name__ == "__main__":
    main()
