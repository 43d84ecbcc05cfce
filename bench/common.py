"""Shared helpers of the benchmarks: a cached synthetic KITTI folder, medians, tables."""

from __future__ import annotations

import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "bench-out"
SHARED_DATA = ROOT.parent / "shared" / "data"
"""The project's shared data beside the checkout (``../shared/data``), found as the tests find
it (tests/factories.py): real KITTI ground truth, MCAP samples. Benches that need it say so and
skip when it is missing."""

from core.text import table  # noqa: E402, F401  (after the path insert; benches import it from here)


def synthetic_kitti(frames_per_seq: int, sequences: int, width: int, height: int) -> Path:
    """Render (once; cached under bench-out/) a KITTI-layout folder of synthetic sequences."""
    root = OUT / f"kitti_{sequences}x{frames_per_seq}_{width}x{height}"
    done = root / ".complete"
    if not done.exists():
        print(f"rendering {sequences} x {frames_per_seq} frames at {width}x{height} (cached)")
        jobs = [(root, f"{i:02d}", frames_per_seq, width, height, i) for i in range(sequences)]
        with ProcessPoolExecutor(os.cpu_count()) as pool:
            list(pool.map(_render, jobs))
        done.touch()
    return root


def _render(job) -> None:
    from ingest.synth import generate_sequence

    root, name, n, width, height, seed = job
    generate_sequence(root, name, num_frames=n, width=width, height=height, seed=seed)


def tree_rss(pid: int) -> int:
    """Resident bytes of process ``pid`` and all its descendants now (Linux /proc)."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            pages = int((d / "statm").read_text().split()[1])
        except (OSError, ValueError, IndexError):
            continue  # the process ended while we looked
        children.setdefault(ppid, []).append(int(d.name))
        rss[int(d.name)] = pages * os.sysconf("SC_PAGE_SIZE")
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        total += rss.get(p, 0)
        todo += children.get(p, [])
    return total


def median(values: list[float]) -> float:
    return statistics.median(values)


SUMMARY_DIR = OUT / "summary"
"""Where each bench saves its summary lines (``NAME.txt``); ``make bench-docs``
(scripts/bench_docs.py) copies them to bench/results/ and writes the docs' figures from them."""


def save_summary(name: str, lines: list[str]) -> Path:
    """Print a bench's summary lines (its last lines, one per target: ``bench: NAME ratio=R
    target=T pass|FAIL``) and save them to ``bench-out/summary/{name}.txt`` after a header
    naming the command, the date (UTC) and the machine. ``name``: the bench file's stem for a
    full run (what the docs' headline shows), with a suffix for a partial one (``infer_rss``)."""
    import datetime
    import shlex

    for line in lines:
        print(line)
    argv = [Path(sys.argv[0]).resolve().relative_to(ROOT).as_posix(), *sys.argv[1:]]
    header = [
        f"# command: python {shlex.join(argv)}",
        f"# date: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC",
        f"# machine: {machine()}",
    ]
    SUMMARY_DIR.mkdir(parents=True, exist_ok=True)
    path = SUMMARY_DIR / f"{name}.txt"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(header + list(lines)) + "\n")
    tmp.replace(path)  # a bench killed while saving leaves the previous file whole
    return path


def machine() -> str:
    """One line: CPUs and their model, and torch's version and threads when torch is loaded
    (a figure at 1 thread and one at 2 are different figures)."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = f" ({line.split(':', 1)[1].strip()})"
                break
    except OSError:
        pass
    parts = [f"{os.cpu_count()} CPUs{model}"]
    torch = sys.modules.get("torch")
    if torch is not None:
        parts.append(f"torch {torch.__version__}, {torch.get_num_threads()} torch threads")
    if os.environ.get("OMP_NUM_THREADS"):
        parts.append(f"OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}")
    one, _, fifteen = os.getloadavg()  # others' work on the same CPUs moves every figure
    parts.append(f"load {one:.1f} (1 min), {fifteen:.1f} (15 min) at the end")
    return ", ".join(parts)


def synthetic_mcap(kitti_root: Path, repeats: int = 1, calibrated: bool = False) -> Path:
    """Every sequence of a synthetic KITTI folder, one after the other (``repeats`` times), as
    one MCAP log (foxglove JPEG CompressedImage + PoseInFrame, zstd chunks; cached). Each
    sequence's trajectory continues from where the previous one ended, times run on at 10 Hz.

    ``calibrated``: with one CameraCalibration message, the first sequence's ``calib.txt`` P2
    (fx, fy, cx, cy): ``deploy infer`` needs a camera to resample from (the randomised worlds
    draw one camera per sequence, so the later sequences' poses are estimated through a
    slightly wrong camera: a speed bench's log, not an accuracy one)."""
    import cv2
    import numpy as np

    from core.trajectory_io import read_kitti_poses
    from ingest.kitti import read_calib
    from ingest.mcap.writer import write_camera_log

    tag = ("" if repeats == 1 else f"_x{repeats}") + ("_calib" if calibrated else "")
    log = OUT / f"{kitti_root.name}_all{tag}.mcap"
    if not log.exists():
        frames, poses = [], []
        for seq in sorted((kitti_root / "sequences").iterdir()) * repeats:
            paths = sorted((seq / "image_2").glob("*.png"))
            frames += [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]
            P = read_kitti_poses(kitti_root / "poses" / f"{seq.name}.txt")
            base = poses[-1] if poses else np.eye(4)
            poses += list(base @ np.linalg.inv(P[0]) @ P)
        t = np.arange(len(frames), dtype=np.int64) * 100_000_000
        intrinsics = None
        if calibrated:
            first = sorted((kitti_root / "sequences").iterdir())[0]
            P2 = read_calib(first / "calib.txt")["P2"]
            intrinsics = (P2[0, 0], P2[1, 1], P2[0, 2], P2[1, 2])
        tmp = log.with_suffix(".tmp")
        write_camera_log(
            tmp,
            frames,
            t,
            poses=np.stack(poses),
            encoding="protobuf",
            image_format="jpeg",
            intrinsics=intrinsics,
        )
        tmp.rename(log)
    return log


# ------------------------------------------------------------------------------------------
# FLOPs (bench/train.py and bench/train_gpu.py count alike)


def forward_flops(model, frames) -> tuple[float, list]:
    """Forward FLOPs of one call (2 per multiply-add of every convolution and matrix product,
    counted on the aten ops by ``torch.utils.flop_counter``, so convolutions called through
    ``F.conv2d`` count too, as the ConvGRU's stacked gates are), and each Conv2d / Linear
    module's (module, input shape) as it ran, for the ceiling."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    shapes = []

    def hook(m, inp, out):
        shapes.append((m, tuple(inp[0].shape)))

    hs = [
        m.register_forward_hook(hook)
        for m in model.modules()
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))
    ]
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        model(frames)
    for h in hs:
        h.remove()
    return float(counter.get_total_flops()), shapes


def ceiling_flops(shapes: list, rounds: int = 5, bf16: bool = False) -> float:
    """FLOP/s of the model's own conv/linear layers alone, forward + backward, at the shapes of
    one training step (same ops, no data, no Python loop around them); ``bf16``: under bf16
    autocast with channels-last, as ``runtime.precision = "bf16"`` trains."""
    import copy

    import torch

    work = []
    for m, shape in shapes:
        layer = copy.deepcopy(m).train()
        x = torch.randn(shape, requires_grad=True)
        if bf16 and x.dim() == 4:
            layer = layer.to(memory_format=torch.channels_last)
            x = x.detach().to(memory_format=torch.channels_last).requires_grad_()
        work.append((layer, x))
    flops_fwd = 0.0
    for layer, x in work:
        out = layer(x)
        if isinstance(layer, torch.nn.Conv2d):
            k = layer.kernel_size[0] * layer.kernel_size[1] * layer.in_channels // layer.groups
            flops_fwd += 2.0 * k * out.numel()
        else:
            flops_fwd += 2.0 * layer.in_features * out.numel()
    times = []
    for _ in range(rounds + 1):
        t = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            for layer, x in work:
                layer(x).float().sum().backward()
        times.append(time.perf_counter() - t)
    return 3 * flops_fwd / median(times[1:])


def gemm_flops(dtype, n: int = 2048, rounds: int = 5) -> float:
    """FLOP/s of an n x n matrix product in ``dtype`` (torch.float32, torch.bfloat16): what
    the machine's matrix units give when nothing else is in the way."""
    import torch

    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    times = []
    for _ in range(rounds + 1):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return 2.0 * n**3 / median(times[1:])
