"""The per-face painter that ``ingest.synth.raster.paint_faces`` replaced (kept as a reference).

``paint_faces`` blends faces in batches of non-overlapping boxes; this is the loop it was, one
face at a time (revision 891c78b's ``draw_scenery`` after its projection, which both share as
``raster.project_faces``). tests/test_synth.py renders with both and wants the same bytes.
"""

from __future__ import annotations

import cv2
import numpy as np

from ingest.synth.raster import FLAT, SUBPIXEL_BITS, Faces


def paint_faces(img, sc, library, means, f: Faces) -> None:
    scale = 1 << SUBPIXEL_BITS
    for i in np.flatnonzero(np.all(f.size > 0, axis=1)):
        face = f.faces[i]
        x0, y0 = f.box0[i]
        rw, rh = f.size[i]
        uv = f.uv[i] if f.polys[i] is None else f.polys[i]
        mask = np.zeros((rh, rw), np.uint8)
        pts = np.rint((uv - [x0, y0]) * scale).astype(np.int32)
        cv2.fillConvexPoly(mask, pts, 255, cv2.LINE_AA, SUBPIXEL_BITS)
        tex_id, var = sc.texture[face], sc.variant[face]
        if rw * rh <= 24 or tex_id in FLAT:  # a few pixels, or a plain colour: no warp
            patch = means[tex_id][var]
        else:
            chain = library[tex_id][var]
            level = int(min(max(f.level[i], 0), len(chain) - 1))
            s = 0.5**level
            M = f.Hi[i] @ np.array([[1.0, 0.0, x0], [0.0, 1.0, y0], [0.0, 0.0, 1.0]])
            M[:2] *= s  # ROI pixels -> texels of that level
            patch = cv2.warpPerspective(
                chain[level],
                M,
                (int(rw), int(rh)),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_WRAP,
            )
        col = patch * f.cols[i] + f.haze[i]
        alpha = mask.astype(np.float32)[..., None] * np.float32(1.0 / 255.0)
        roi = img[y0 : y0 + rh, x0 : x0 + rw]
        roi += alpha * (col - roi)
