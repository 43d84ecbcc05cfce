"""Drawing the scenery's textured quads into an image: culling, clipping, painter's algorithm.

Camera frame = KITTI (x right, y down, z forward, metres); pixels (u right, v down), the pixel
centre of column u at coordinate u. Each visible face is mapped with the homography that sends
its texture rectangle to its camera-space corners (computed in homogeneous coordinates, so it
stays valid for faces that cross the near plane), warped into its screen bounding box only, and
blended through an anti-aliased polygon mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ingest.synth.scenery import CAR_PAINT, GLASS, ROOF, Scenery

NEAR_M = 0.3  # near clipping plane, m
VIEW_M = 220.0  # objects farther than this are lost in the haze anyway
SUBPIXEL_BITS = 4  # fillConvexPoly fixed-point precision
FLAT = (CAR_PAINT, GLASS, ROOF)  # plain-colour textures: drawn without a warp


def _square_to_quad(p: np.ndarray) -> np.ndarray:
    """(F, 3, 3) homographies sending unit-square corners (0,0),(1,0),(1,1),(0,1) to the
    homogeneous points p[:, 0..3] (F, 4, 3); exact for planar quads, any sign of depth."""
    p0, p1, p2, p3 = p[:, 0], p[:, 1], p[:, 2], p[:, 3]
    A = np.stack([p1, p3, -p0], axis=2)  # columns
    abg = np.linalg.solve(A, p2[..., None])[..., 0]
    a, b, g = abg[:, 0:1], abg[:, 1:2], abg[:, 2:3]
    return np.stack([a * p1 - g * p0, b * p3 - g * p0, g * p0], axis=2)


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-space polygon (k, 3) against z >= NEAR_M."""
    out = []
    k = len(poly)
    for i in range(k):
        a, b = poly[i], poly[(i + 1) % k]
        ina, inb = a[2] >= NEAR_M, b[2] >= NEAR_M
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)


def visible_objects(sc: Scenery, R_cw: np.ndarray, cam: np.ndarray, K: np.ndarray, size):
    """Indices of objects whose bounding spheres meet the view frustum, farthest first."""
    if len(sc.radius) == 0:
        return np.zeros(0, int), np.zeros(0)
    d = sc.centre - cam[None]
    dist = np.linalg.norm(d, axis=1)
    near = np.flatnonzero(dist < VIEW_M + sc.radius)
    X = d[near] @ R_cw.T
    r = sc.radius[near]
    w, h = size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    planes = np.array(
        [[1, 0, cx / fx], [-1, 0, (w - cx) / fx], [0, 1, cy / fy], [0, -1, (h - cy) / fy]]
    )
    planes /= np.linalg.norm(planes, axis=1, keepdims=True)
    inside = np.all(X @ planes.T > -r[:, None], axis=1) & (X[:, 2] > NEAR_M - r)
    idx = near[inside]
    order = np.argsort(-dist[idx], kind="stable")
    return idx[order], dist[idx][order]


@dataclass
class Faces:
    """The visible faces of one frame, projected: what painting needs, per face ``i`` (index
    into ``faces``, the scenery's face ids, far to near)."""

    faces: np.ndarray  # (F,) scenery face ids
    polys: list  # (k, 2) clipped screen polygon of a face crossing the near plane, else None
    uv: np.ndarray  # (F, 4, 2) screen corners (pixels) of the faces wholly in front
    box0: np.ndarray  # (F, 2) int top-left pixel of the face's screen box
    size: np.ndarray  # (F, 2) int box width, height (a face with a side <= 0 is off screen)
    Hi: np.ndarray  # (F, 3, 3) pixels -> level-0 texels
    level: np.ndarray  # (F,) mip level before clamping to the chain
    cols: np.ndarray  # (F, 3) shading x (1 - fog)
    haze: np.ndarray  # (F, 3) fog x haze colour


def draw_scenery(img, sc: Scenery, library, means, tiles, R_cw, cam, K, shade_fn, fog_fn, haze):
    """Paint the scenery into ``img`` ((H, W, 3) float32 RGB in [0, 1]) in place.

    ``R_cw`` rotates world to camera, ``cam`` is the camera centre in the world, ``library`` is
    [texture][variant] -> mip chain, ``means`` (T, V, 3) their mean colours (for faces of a few
    pixels), ``tiles`` (T, V, 2) their level-0 size (texels across, down),
    ``shade_fn(normals)`` the lighting factor of faces, ``fog_fn(dist)`` the fraction of the
    ``haze`` colour (RGB) mixed in at a distance.
    """
    f = project_faces(img.shape[:2], sc, tiles, R_cw, cam, K, shade_fn, fog_fn, haze)
    if f is not None:
        paint_faces(img, sc, library, means, f)


def project_faces(shape, sc: Scenery, tiles, R_cw, cam, K, shade_fn, fog_fn, haze) -> Faces | None:
    """Cull, clip and project the scenery for an image of ``shape`` (H, W); None: nothing
    in view. Arguments as :func:`draw_scenery`'s."""
    h, w = shape
    objs, dist = visible_objects(sc, R_cw, cam, K, (w, h))
    if len(objs) == 0:
        return None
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
        return None
    # Unit square -> pixels, then level-0 texels of the repeated tile -> pixels, inverted.
    H = K[None] @ _square_to_quad(Xc)
    tile = tiles[sc.texture[faces], sc.variant[faces]]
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
    if sc.light is not None:  # faces out of the sun (a tunnel's inside) have their own light
        fixed = sc.light[faces]
        shade = np.where(np.isnan(fixed), shade, fixed).astype(np.float32)
    fog = fog_fn(fdist)
    cols = shade[:, None] * (1.0 - fog[:, None]) * np.ones(3, np.float32)
    haze_part = fog[:, None] * haze
    return Faces(faces, polys, uv_all, box0, size, Hi, level_f, cols, haze_part)


def paint_faces(img, sc: Scenery, library, means, f: Faces) -> None:
    """Blend the projected faces into ``img``, far to near (the painter's algorithm).

    Batched: a Python loop per face was this renderer's cost (~450 faces a frame). Faces whose
    boxes do not overlap can be blended in either order, so each face goes one layer above the
    highest earlier face its box overlaps, and each layer is blended in one vectorised step.
    Per pixel the faces still blend in the same order, with the same float operations as face
    by face: the image is bit for bit the one the per-face loop painted
    (``tests/synth_reference.py``).
    """
    h, w = img.shape[:2]
    faces, polys, uv_all, box0, size = f.faces, f.polys, f.uv, f.box0, f.size
    idx = np.flatnonzero(np.all(size > 0, axis=1))
    if len(idx) == 0:
        return
    boxes = np.concatenate([box0, size], axis=1)[idx]
    layer = np.empty(len(idx), np.int64)
    depth = np.zeros((h, w), np.int32)  # highest layer painted at each pixel so far
    for j, (x0, y0, rw, rh) in enumerate(boxes.tolist()):
        cell = depth[y0 : y0 + rh, x0 : x0 + rw]
        layer[j] = top = cell.max() + 1
        cell[...] = top
    order = np.argsort(layer, kind="stable")  # within a layer: drawing order
    idx, boxes, layer = idx[order], boxes[order], layer[order]
    npx = boxes[:, 2] * boxes[:, 3]
    start = np.r_[0, np.cumsum(npx)]
    total = int(start[-1])
    mask = np.zeros(total, np.uint8)  # every face's coverage, face after face
    patch = np.zeros((total, 3), np.float32)  # every face's warped texture (textured faces)
    warped = np.zeros(len(idx), bool)
    scale = 1 << SUBPIXEL_BITS
    pts_all = np.rint((uv_all - box0[:, None, :]) * scale).astype(np.int32)
    tex_f, var_f = sc.texture[faces], sc.variant[faces]
    tex, var = tex_f.tolist(), var_f.tolist()
    shift = np.zeros((len(faces), 3, 3))
    shift[:, 0, 0] = shift[:, 1, 1] = shift[:, 2, 2] = 1.0
    shift[:, :2, 2] = box0
    M_all = f.Hi @ shift  # ROI pixels -> level-0 texels
    levels = f.level.tolist()
    for j, (i, (x0, y0, rw, rh), a) in enumerate(
        zip(idx.tolist(), boxes.tolist(), start.tolist(), strict=False)
    ):
        if polys[i] is None:
            pts = pts_all[i]
        else:
            pts = np.rint((polys[i] - [x0, y0]) * scale).astype(np.int32)
        b = a + rw * rh
        cv2.fillConvexPoly(mask[a:b].reshape(rh, rw), pts, 255, cv2.LINE_AA, SUBPIXEL_BITS)
        tex_id, v = tex[i], var[i]
        if rw * rh <= 24 or tex_id in FLAT:  # a few pixels, or a plain colour: no warp
            continue
        warped[j] = True
        chain = library[tex_id][v]
        level = int(min(max(levels[i], 0), len(chain) - 1))
        M = M_all[i]
        if level:
            M = M.copy()
            M[:2] *= 0.5**level  # ROI pixels -> texels of that level
        cv2.warpPerspective(
            chain[level],
            M,
            (rw, rh),
            dst=patch[a:b].reshape(rh, rw, 3),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_WRAP,
        )
    # Per pixel of every face: its face, image pixel, colour (texture or mean, shaded, hazed).
    face = np.repeat(np.arange(len(idx)), npx)
    local = np.arange(total) - start[:-1][face]
    bw = boxes[face, 2]
    row = local // bw
    pix = (boxes[face, 1] + row) * w + boxes[face, 0] + (local - row * bw)
    fi = idx[face]
    plain = ~warped[face]
    patch[plain] = means[tex_f, var_f][fi[plain]]
    col = patch * f.cols[fi] + f.haze[fi]
    alpha = _ALPHA[mask]
    flat_img = img.reshape(-1, 3)
    bounds = np.flatnonzero(np.diff(layer)) + 1
    for a, b in zip(
        start[np.r_[0, bounds]].tolist(), start[np.r_[bounds, len(idx)]].tolist(), strict=True
    ):
        p = pix[a:b]
        roi = flat_img[p]
        flat_img[p] = roi + alpha[a:b] * (col[a:b] - roi)


_ALPHA = (np.arange(256, dtype=np.float32) * np.float32(1.0 / 255.0))[:, None]  # mask -> alpha
