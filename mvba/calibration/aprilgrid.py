"""AprilGrid tag corners refined as saddles that do not look into the tag (issue 16).

A tag corner of Kalibr's AprilGrid is a saddle: the tag's black border and the gap's black
square meet diagonally between two white gap strips. cornerSubPix's square window must stay
inside the tag's 2-bit border (0.2 x the edge) or it reaches the code bits, whose pattern
differs from tag to tag; even then the render's blur carries them in (a bias of ~0.02 px tied
to each tag corner, docs/calibration.md "Boards"). Here the saddle condition of cornerSubPix,
sum_p g_p g_p^T (p - q) = 0 over the pixels p of a disc around q (3x3 Sobel gradients g), is
solved without the pixels deeper than `TAG_MARGIN_PX` inside the tag's quadrant (along both
of its sides through the corner), on a disc of `SADDLE_RADIUS` x the edge (at least 2 px):
only the edges of the tag's border, the gap square and the strips. Tags found whole (their
four corners give the two side directions); a corner of a partial tag keeps cornerSubPix's
window (`detect.refine_tag_corners`). Tags too small to decode are refined from the corners a
quick calibration predicts (`mvba.calibration.pipeline._predicted_tags`, `max_move`).
"""
from __future__ import annotations

import numpy as np

__all__ = ["SADDLE_RADIUS", "TAG_MARGIN_PX", "refine_tag_saddles", "refine_whole_tags"]

# disc radius x the tag's edge: within the gap square (0.3 of the edge for Kalibr's default
# tagSpacing; 0.28 reached its far corners: p95 4 px); 0.17 and 0.2 measured on rendered
# stereo2 sets, 0.17 the better (docs/calibration.md "Boards"); pixels deeper than the margin
# inside the tag along both of its sides are left out (1.0 px: code bits back, worse)
SADDLE_RADIUS = 0.17
TAG_MARGIN_PX = 1.5
ITERATIONS = 8


def _gradients(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    g32 = gray.astype(np.float32)
    return (cv2.Sobel(g32, cv2.CV_32F, 1, 0, ksize=3) / 8.0,
            cv2.Sobel(g32, cv2.CV_32F, 0, 1, ksize=3) / 8.0)


def refine_tag_saddles(gray: np.ndarray, quads: np.ndarray, radius: float = SADDLE_RADIUS,
                       margin: float = TAG_MARGIN_PX, max_move: float | None = None,
                       min_radius: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Tag corners quads (K, 4, 2) (OpenCV's corner order, pixels) refined as saddles that
    leave out the tag's interior, on discs of `radius` x the edge, at least `min_radius` px:
    (refined (K, 4, 2), kept (K, 4) bool: converged, a well-conditioned system, moved at most
    the disc's radius or `max_move` px)."""
    gx, gy = _gradients(gray)
    H, W = gray.shape
    K = len(quads)
    q = quads.reshape(-1, 2).astype(np.float64).copy()
    a = (np.roll(quads, -1, axis=1) - quads).reshape(-1, 2)      # towards corner m + 1
    b = (np.roll(quads, 1, axis=1) - quads).reshape(-1, 2)       # towards corner m - 1
    edge = 0.5 * (np.linalg.norm(a, axis=1) + np.linalg.norm(b, axis=1))
    R = np.maximum(radius * edge, min_radius)
    basis = np.linalg.inv(np.stack([a / np.linalg.norm(a, axis=1, keepdims=True),
                                    b / np.linalg.norm(b, axis=1, keepdims=True)], -1))
    r = int(np.ceil(R.max())) + 1
    o = np.arange(-r, r + 1)
    off = np.stack(np.meshgrid(o, o), -1).reshape(-1, 2).astype(np.float64)     # (M, 2)
    ok = np.ones(len(q), bool)
    start = q.copy()
    for _ in range(ITERATIONS):
        p = np.round(q)[:, None, :] + off[None]                                   # (n, M, 2)
        xi = np.clip(p[..., 0], 0, W - 1).astype(int)
        yi = np.clip(p[..., 1], 0, H - 1).astype(int)
        g = np.stack([gx[yi, xi], gy[yi, xi]], -1).astype(np.float64)
        rel = p - q[:, None, :]
        st = np.einsum("nij,nmj->nmi", basis, rel)          # along the tag's two sides, px
        w = (np.linalg.norm(rel, axis=2) <= R[:, None]) \
            & ~((st[..., 0] > margin) & (st[..., 1] > margin))
        w &= (p[..., 0] >= 0) & (p[..., 0] < W) & (p[..., 1] >= 0) & (p[..., 1] < H)
        G = np.einsum("nm,nmi,nmj->nij", w, g, g)
        rhs = np.einsum("nm,nmi,nmj,nmj->ni", w, g, g, p)
        det = G[:, 0, 0] * G[:, 1, 1] - G[:, 0, 1] ** 2
        good = det > 1e-6 * np.maximum(G[:, 0, 0] + G[:, 1, 1], 1e-12) ** 2
        ok &= good
        Gs = np.where(good[:, None, None], G, np.eye(2))
        new = np.linalg.solve(Gs, np.where(good[:, None], rhs, q)[..., None])[..., 0]
        step = np.linalg.norm(new - q, axis=1)
        q = np.where(good[:, None], new, q)
        if np.all(step < 1e-3):
            break
    limit = R if max_move is None else np.minimum(R, max_move)
    ok &= np.linalg.norm(q - start, axis=1) <= limit
    return q.reshape(K, 4, 2), ok.reshape(K, 4)


def refine_whole_tags(gray: np.ndarray, ids: np.ndarray, px: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corners px (n, 2) with AprilGrid corner ids (n,) refined by `refine_tag_saddles` where
    all four corners of their tag are among them: (pixels (n, 2), kept (n,) bool, whole (n,)
    bool: the corner's tag was refined; the others are returned unchanged)."""
    out, done = px.astype(np.float64).copy(), np.zeros(len(ids), bool)
    tag, m = ids // 4, ids % 4
    tags, inv, count = np.unique(tag, return_inverse=True, return_counts=True)
    in_whole = count[inv] == 4
    whole = tags[count == 4]
    if not len(whole):
        return out, done, in_whole
    rows = np.full((len(whole), 4), -1)
    pos = np.searchsorted(whole, tag)
    sel = np.flatnonzero(np.isin(tag, whole))
    rows[pos[sel], m[sel]] = sel
    q, ok = refine_tag_saddles(gray, px[rows])
    out[rows.ravel()] = q.reshape(-1, 2)
    done[rows.ravel()] = ok.ravel()
    return out, done, in_whole
