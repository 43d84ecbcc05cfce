"""The per-face painter that ingest.synth.raster.draw_scenery replaced (kept as a reference).

``draw_scenery`` now blends faces in batches of non-overlapping boxes; this is the loop it
was, one face at a time (revision 891c78b, only its signature extended by the unused
``tiles``). tests/test_synth.py renders with both and wants the same bytes.
"""

from __future__ import annotations

import cv2
import numpy as np

from ingest.synth.raster import (
    FLAT,
    NEAR_M,
    SUBPIXEL_BITS,
    _clip_near,
    _square_to_quad,
    visible_objects,
)


def draw_scenery(img, sc, library, means, tiles, R_cw, cam, K, shade_fn, fog_fn, haze):  # noqa: ARG001
    """Paint the scenery into ``img`` ((H, W, 3) float32 RGB in [0, 1]) in place.

    ``R_cw`` rotates world to camera, ``cam`` is the camera centre in the world, ``library`` is
    [texture][variant] -> mip chain, ``means`` the same as mean colours (for sub-pixel faces),
    ``shade_fn(normals)`` the lighting factor of faces, ``fog_fn(dist)`` the fraction of the
    ``haze`` colour (RGB) mixed in at a distance.
    """
    h, w = img.shape[:2]
    objs, dist = visible_objects(sc, R_cw, cam, K, (w, h))
    if len(objs) == 0:
        return
    counts = sc.start[objs + 1] - sc.start[objs]
    faces = np.repeat(sc.start[objs] - np.cumsum(np.r_[0, counts[:-1]]), counts) + np.arange(
        counts.sum()
    )
    fdist = np.repeat(dist, counts)
    corners = sc.corners[faces]
    front = np.einsum("fk,fk->f", sc.normals[faces], cam[None] - corners[:, 0]) > 1e-9
    faces, fdist, corners = faces[front], fdist[front], corners[front]
    Xc = (corners - cam) @ R_cw.T  # (F, 4, 3) camera frame
    zmin, zmax = Xc[..., 2].min(axis=1), Xc[..., 2].max(axis=1)
    keep = zmax > NEAR_M
    faces, fdist, Xc, zmin = faces[keep], fdist[keep], Xc[keep], zmin[keep]
    if len(faces) == 0:
        return
    # Unit square -> pixels, then level-0 texels of the repeated tile -> pixels, inverted.
    H = K[None] @ _square_to_quad(Xc)
    tile = np.array(
        [
            [len(library[t][v][0][0]), len(library[t][v][0])]
            for t, v in zip(sc.texture[faces], sc.variant[faces], strict=True)
        ],
        np.float64,
    )
    span = sc.repeat[faces] * tile  # texels across the face (u, v)
    H[:, :, 0] /= span[:, 0:1]
    H[:, :, 1] /= span[:, 1:2]
    Hi = np.linalg.inv(H)  # pixels -> texels
    # Screen polygons: most faces lie wholly in front of the near plane (vectorised).
    polys = [None] * len(faces)
    front_all = zmin >= NEAR_M
    uv_all = Xc[..., :2] / np.where(front_all[:, None, None], Xc[..., 2:3], 1.0)
    uv_all = uv_all * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    lo, hi = uv_all.min(axis=1), uv_all.max(axis=1)
    for i in np.flatnonzero(~front_all):
        poly = _clip_near(Xc[i])
        polys[i] = poly[:, :2] / poly[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        lo[i], hi[i] = polys[i].min(axis=0), polys[i].max(axis=0)
    box0 = np.maximum(np.floor(lo), 0).astype(int)
    box1 = np.minimum(np.ceil(hi).astype(int) + 1, [w, h])
    size = box1 - box0
    ok = np.all(size > 0, axis=1)
    # Texels per pixel at the box centre picks the mip level (no shimmer on far faces):
    # the Jacobian of q -> (Hi q)_xy / (Hi q)_z is (A - m c^T) / w.
    q = np.concatenate([0.5 * (box0 + box1), np.ones((len(faces), 1))], axis=1)
    hq = np.einsum("fij,fj->fi", Hi, q)
    wq = hq[:, 2:3]
    m = hq[:, :2] / wq
    J = (Hi[:, :2, :2] - m[:, :, None] * Hi[:, 2:3, :2]) / wq[:, :, None]
    area = np.abs(np.linalg.det(J))
    level_f = np.floor(0.5 * np.log2(np.maximum(area, 1e-12)) + 0.3)
    shade = shade_fn(sc.normals[faces])
    fog = fog_fn(fdist)
    cols = shade[:, None] * (1.0 - fog[:, None]) * np.ones(3, np.float32)
    haze_part = fog[:, None] * haze
    scale = 1 << SUBPIXEL_BITS
    for i in np.flatnonzero(ok):
        f = faces[i]
        x0, y0 = box0[i]
        rw, rh = size[i]
        uv = uv_all[i] if polys[i] is None else polys[i]
        mask = np.zeros((rh, rw), np.uint8)
        pts = np.rint((uv - [x0, y0]) * scale).astype(np.int32)
        cv2.fillConvexPoly(mask, pts, 255, cv2.LINE_AA, SUBPIXEL_BITS)
        tex_id, var = sc.texture[f], sc.variant[f]
        if rw * rh <= 24 or tex_id in FLAT:  # a few pixels, or a plain colour: no warp
            patch = means[tex_id][var]
        else:
            chain = library[tex_id][var]
            level = int(min(max(level_f[i], 0), len(chain) - 1))
            s = 0.5**level
            M = Hi[i] @ np.array([[1.0, 0.0, x0], [0.0, 1.0, y0], [0.0, 0.0, 1.0]])
            M[:2] *= s  # ROI pixels -> texels of that level
            patch = cv2.warpPerspective(
                chain[level],
                M,
                (int(rw), int(rh)),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_WRAP,
            )
        col = patch * cols[i] + haze_part[i]
        alpha = mask.astype(np.float32)[..., None] * np.float32(1.0 / 255.0)
        roi = img[y0 : y0 + rh, x0 : x0 + rw]
        roi += alpha * (col - roi)
