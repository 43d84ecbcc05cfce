"""``ingest inspect``: what a store holds, per sequence."""

from __future__ import annotations

import json

import numpy as np

from core.store import ClipStore


def sequence_stats(store: ClipStore, name: str) -> dict:
    """Frames, duration (s), resolution, bytes, pose coverage, speed (m/s), turn rate (deg/s)."""
    meta = store.meta(name)
    t = store.timestamps_ns(name).astype(np.float64) * 1e-9
    poses = store.poses(name)
    known = np.isfinite(poses).all(axis=(1, 2))
    stats = {
        "sequence": name,
        "frames": int(store.num_frames(name)),
        "duration_s": float(t[-1] - t[0]) if len(t) > 1 else 0.0,
        "resolution": f"{meta.width}x{meta.height}",
        "bytes": sum(s.num_bytes for s in store.manifest.shards_of(name)),
        "pose_coverage": float(known.mean()) if len(known) else 0.0,
        "source": meta.source,
    }
    pair = known[:-1] & known[1:]
    dt = np.diff(t)
    ok = pair & (dt > 0)
    if ok.any():
        p = poses
        dist = np.linalg.norm(p[1:, :3, 3] - p[:-1, :3, 3], axis=1)[ok]
        rel_R = np.einsum("nji,njk->nik", p[:-1, :3, :3], p[1:, :3, :3])[ok]
        angle = np.degrees(np.arccos(np.clip((np.trace(rel_R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
        speed, turn = dist / dt[ok], angle / dt[ok]
        stats.update(
            path_length_m=float(dist.sum()),
            speed_mean=float(speed.mean()),
            speed_max=float(speed.max()),
            turn_rate_mean=float(turn.mean()),
            turn_rate_max=float(turn.max()),
        )
    return stats


def inspect_store(uri: str, as_json: bool = False) -> str:
    store = ClipStore.open(uri)
    rows = [sequence_stats(store, n) for n in store.sequences]
    if as_json:
        return "\n".join(json.dumps(r) for r in rows)
    head = [
        "sequence",
        "frames",
        "duration s",
        "size",
        "MB",
        "poses",
        "path m",
        "speed m/s mean/max",
        "turn deg/s mean/max",
    ]
    table = [head]
    for r in rows:
        table.append([
            r["sequence"], str(r["frames"]), f"{r['duration_s']:.1f}", r["resolution"],
            f"{r['bytes'] / 1e6:.1f}", f"{100 * r['pose_coverage']:.0f}%",
            f"{r['path_length_m']:.0f}" if "path_length_m" in r else "-",
            f"{r['speed_mean']:.1f}/{r['speed_max']:.1f}" if "speed_mean" in r else "-",
            f"{r['turn_rate_mean']:.1f}/{r['turn_rate_max']:.1f}" if "turn_rate_mean" in r else "-",
        ])  # fmt: skip
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in table]
    total = sum(r["frames"] for r in rows)
    lines.append(
        f"{len(rows)} sequence(s), {total} frames, store format v{store.manifest.format_version}: {uri}"
    )
    return "\n".join(lines)
