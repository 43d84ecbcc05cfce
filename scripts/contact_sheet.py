"""A contact sheet of the synthetic world: frames of several train-family seeds and of the
held-out family, one labelled row per sequence (its family, seed and main draws).

    python scripts/contact_sheet.py [--out docs/synthetic-world-contact-sheet.png]
        [--train 0 1 2 3 4 5] [--heldout 900 901 902] [--frames 300] [--size 320x96]

Each row is one sequence as `ingest synth` writes it (the same frames, JPEG round trip
included): frames 0, 1/3 and 2/3 of the way, and the darkest-exposed moment of a tunnel if the
drive has one (else the last frame). The PNG is palette-quantised to stay small.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from ingest.from_kitti import parse_size
from ingest.synth.generate import _setup

LABEL_PX = 14


def row(world: str, seed: int, frames: int, width: int, height: int) -> np.ndarray:
    shot = _setup(frames, width, height, seed, None, 0, 1, world)
    picks = [0, frames // 3, 2 * frames // 3, frames - 1]
    if "tunnel_m" in shot.details:
        picks[-1] = int(np.argmax(shot.gains / shot.look.exposure))
    strip = np.hstack([shot.frame(i) for i in picks])
    k = shot.look
    text = (f"{world} seed {seed}: {k.ground}, {k.road}, {k.objects}; camera {k.camera_height_m:.2f} m, "
            f"pitch {k.pitch_deg:+.1f} deg, f x{k.focal_scale:.2f}; fog {k.fog_m:.0f} m; "
            f"{shot.details['vehicles']} vehicles" + ("; tunnel" if "tunnel_m" in shot.details
                                                       else ""))  # fmt: skip
    label = np.full((LABEL_PX, strip.shape[1], 3), 255, np.uint8)
    cv2.putText(label, text, (3, LABEL_PX - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (0, 0, 0), 1,
                cv2.LINE_AA)  # fmt: skip
    return np.vstack([label, strip])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("docs/synthetic-world-contact-sheet.png"))
    p.add_argument("--train", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    p.add_argument("--heldout", type=int, nargs="+", default=[900, 901, 902])
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--size", default="320x96")
    a = p.parse_args()
    w, h = parse_size(a.size)
    rows = [row("train", s, a.frames, w, h) for s in a.train]
    rows += [row("heldout", s, a.frames, w, h) for s in a.heldout]
    sheet = np.vstack([np.vstack([r, np.full((3, r.shape[1], 3), 255, np.uint8)]) for r in rows])
    a.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(sheet).quantize(256, dither=Image.Dither.NONE).save(a.out, optimize=True)
    print(
        f"wrote {a.out} ({a.out.stat().st_size / 1024:.0f} KiB, {sheet.shape[1]}x{sheet.shape[0]})"
    )


if __name__ == "__main__":
    main()
