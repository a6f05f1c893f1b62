"""Drawing of 3D boxes: camera wireframes, a bird's-eye view, one PNG mosaic per frame, videos.

Boxes are [N, 10] in the lidar frame, as the decoder gives them:
(x, y, z) gravity centre, size along the heading, size across, height, yaw, vx, vy, vz.
Colours come from the track ID (a stable hash, the same in every run), or from the class.

Its command line is runtime.apps.visualize (``python -m runtime.apps.visualize render|video``). The live
viewers (Foxglove, rerun) are runtime.viz.
"""

from __future__ import annotations

import colorsys
from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike

from runtime.protocols import StrPath

from .boxes import Boxes3D

NEAR = 0.1  # metres in front of the camera where edges are clipped
# 12 box edges and a cross on the front face (the heading), over the corner order of runtime.boxes.UNIT_CORNERS.
EDGES = (
    (0, 1),
    (1, 2),
    (2, 3),
    (3, 0),
    (4, 5),
    (5, 6),
    (6, 7),
    (7, 4),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
    (0, 5),
    (1, 4),
)
# Mosaic layout of the nuScenes camera order (F, FR, FL, B, BL, BR): left-to-right continuous rows.
NUSCENES_LAYOUT = ((2, 0, 1), (5, 3, 4))


def track_color(track_id: int) -> tuple[int, int, int]:
    """Stable BGR colour of an ID: golden-ratio hue steps, so neighbouring IDs differ."""
    hue = (int(track_id) * 0.6180339887498949) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.85, 1.0)
    return int(b * 255), int(g * 255), int(r * 255)


def box_colors(
    n: int, track_ids: ArrayLike | None = None, labels: ArrayLike | None = None
) -> list[tuple[int, int, int]]:
    """N BGR colours: by track ID if given, else by label, else one colour."""
    if track_ids is not None:
        return [track_color(t) for t in np.asarray(track_ids).reshape(n)]
    if labels is not None:
        return [track_color(1000 + int(k)) for k in np.asarray(labels).reshape(n)]
    return [(0, 255, 255)] * n


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """boxes [N, >=7] -> corners [N, 8, 3] in the same frame (runtime.boxes.Boxes3D.corners)."""
    return Boxes3D(boxes, min_columns=7).corners()


def _check_colors(colors: Sequence[Sequence[int]], n: int) -> list[tuple[int, int, int]]:
    if len(colors) != n:
        raise ValueError(f"colors: expected {n} BGR colours (one per box), got {len(colors)}")
    return [(int(color[0]), int(color[1]), int(color[2])) for color in colors]


def _check_boxes(boxes: ArrayLike) -> np.ndarray:
    return Boxes3D(boxes, min_columns=7).array.astype(np.float64, copy=False)


def project_box_edges(corners: np.ndarray, lidar2img: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """corners [..., 8, 3], lidar2img [..., 4, 4] (leading dims broadcast: [N, 8, 3] with one [4, 4], or
    box i with camera i) -> (start [..., E, 2], end [..., E, 2], visible [..., E]), E = len(EDGES).

    The two pixel end points of every edge of EDGES, clipped at NEAR metres in front of the camera;
    visible is False for an edge wholly behind it (its end points are then meaningless).
    """
    corners = np.asarray(corners, dtype=np.float64)
    l2i = np.asarray(lidar2img, dtype=np.float64)
    points = np.concatenate([corners, np.ones((*corners.shape[:-1], 1))], axis=-1)  # [..., 8, 4]
    hom = points @ np.swapaxes(l2i, -1, -2)
    a, b = (np.array(ends) for ends in zip(*EDGES))
    pa, pb = hom[..., a, :3], hom[..., b, :3]  # [(K,) N, E, 3]
    da, db = pa[..., 2:], pb[..., 2:]
    visible = ~((da < NEAR) & (db < NEAR))[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        pa_clip = np.where(da < NEAR, pa + (pb - pa) * (NEAR - da) / (db - da), pa)
        pb_clip = np.where((da >= NEAR) & (db < NEAR), pb + (pa - pb) * (NEAR - db) / (da - db), pb)
        start, end = pa_clip[..., :2] / pa_clip[..., 2:], pb_clip[..., :2] / pb_clip[..., 2:]
    return start, end, visible


def project_edges(corners: np.ndarray, lidar2img: np.ndarray) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """corners [8, 3], lidar2img [4, 4] -> per edge of EDGES the two pixel end points, or None.

    Edges are clipped at NEAR metres in front of the camera; an edge wholly behind is None.
    """
    start, end, visible = project_box_edges(np.asarray(corners)[None], lidar2img)
    return [(p, q) if ok else None for p, q, ok in zip(start[0], end[0], visible[0])]


def clip_segments(
    start: ArrayLike, end: ArrayLike, width: ArrayLike, height: ArrayLike
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments start-end ([..., 2] float pixels) clipped to the pixels of a width x height image
    (Liang-Barsky; width and height may be arrays broadcasting against start[..., 0], one image size per
    camera): (start [..., 2], end [..., 2], inside [...]); inside is False for a segment with no part in
    the image (its end points are then meaningless)."""
    p = np.asarray(start, dtype=np.float64)
    d = np.asarray(end, dtype=np.float64) - p
    lo = np.zeros(2)
    hi = np.stack(np.broadcast_arrays(np.asarray(width, np.float64) - 1.0, np.asarray(height, np.float64) - 1.0), -1)
    t0 = np.zeros(p.shape[:-1])
    t1 = np.ones(p.shape[:-1])
    inside = np.isfinite(p).all(axis=-1) & np.isfinite(d).all(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in (0, 1):
            for step, room in ((-d[..., axis], p[..., axis] - lo[axis]), (d[..., axis], hi[..., axis] - p[..., axis])):
                inside &= (step != 0) | (room >= 0)
                t = room / step
                t0 = np.where(step < 0, np.maximum(t0, t), t0)
                t1 = np.where(step > 0, np.minimum(t1, t), t1)
    inside &= t0 <= t1
    # The clip keeps the end points on the border exactly (the products above may round a hair outside).
    return np.clip(p + t0[..., None] * d, lo, hi), np.clip(p + t1[..., None] * d, lo, hi), inside


def _line(img: np.ndarray, p: np.ndarray, q: np.ndarray, color: tuple[int, int, int], thickness: int) -> None:
    a, b, inside = clip_segments(p, q, img.shape[1], img.shape[0])
    if inside:
        cv2.line(
            img, tuple(int(v) for v in np.round(a)), tuple(int(v) for v in np.round(b)), color, thickness, cv2.LINE_AA
        )


def in_view(corners: np.ndarray, lidar2img: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """[N] bool: boxes (corners [N, 8, 3]) that may show in an image of size (H, W) through lidar2img [4, 4].

    False only where nothing of the box can be drawn: every corner is closer than NEAR (behind the
    camera), or every corner is in front and their projections lie wholly outside the image.
    """
    m = np.asarray(lidar2img, dtype=np.float64)
    hom = corners @ m[:3, :3].T + m[:3, 3]
    depth = hom[..., 2]
    front = depth >= NEAR
    all_front = front.all(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = hom[..., :2] / np.where(front, depth, 1.0)[..., None]
    lo, hi = uv.min(axis=1), uv.max(axis=1)
    h, w = image_hw
    inside = (hi[:, 0] >= -1) & (lo[:, 0] <= w + 1) & (hi[:, 1] >= -1) & (lo[:, 1] <= h + 1)
    visible: np.ndarray = front.any(axis=1) & (~all_front | inside)
    return visible


def draw_cameras(
    images: Sequence[np.ndarray | None],
    lidar2img: np.ndarray,
    boxes: np.ndarray,
    colors: Sequence[tuple[int, int, int]],
    thickness: int = 2,
) -> list[np.ndarray]:
    """Box wireframes drawn on copies of K BGR images.

    images: K uint8 [H, W, 3] (None: a grey placeholder of 900x1600); lidar2img: [K, 4, 4]
    mapping lidar points to pixels of *these* images (Rig.source_lidar2img for the camera
    images, Rig.lidar2img for the network input); boxes: [N, 10]; colors: N BGR tuples.
    """
    boxes = _check_boxes(boxes)
    colors = _check_colors(colors, len(boxes))
    lidar2img = np.asarray(lidar2img, dtype=np.float64)
    if lidar2img.shape != (len(images), 4, 4):
        raise ValueError(f"lidar2img: expected [{len(images)}, 4, 4] (one per image), got {list(lidar2img.shape)}")
    corners = box_corners(boxes)
    out = []
    for img, l2i in zip(images, lidar2img):
        canvas = np.full((900, 1600, 3), 64, np.uint8) if img is None else img.copy()
        visible = in_view(corners, l2i, canvas.shape[:2]) if len(corners) else np.zeros(0, bool)
        for corner, color in ((c, col) for c, col, v in zip(corners, colors, visible) if v):
            for edge in project_edges(corner, l2i):
                if edge is not None:
                    _line(canvas, edge[0], edge[1], color, thickness)
        out.append(canvas)
    return out


LABEL_FONT, LABEL_SCALE, LABEL_PAD = cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1  # the BEV's track-id labels
LABEL_GAP = 5  # pixels between a box centre and its label


def bev_label_boxes(
    centres_px: np.ndarray, texts: Sequence[str], size_px: int
) -> list[tuple[int, int, int, int] | None]:
    """Where the BEV writes each label: [x0, y0, x1, y1] pixel rectangles (text plus LABEL_PAD) that overlap
    neither each other nor the picture's edge, or None for a label left out.

    centres_px: [N, 2] box centres in BEV pixels; texts: N labels. Each label tries the four corners
    beside its centre (upper right first), then twice as far; the first free place wins.
    """
    placed: list[tuple[int, int, int, int]] = []
    out: list[tuple[int, int, int, int] | None] = []
    for (cx, cy), text in zip(np.asarray(centres_px, dtype=np.float64).reshape(-1, 2), texts):
        (w, h), base = cv2.getTextSize(text, LABEL_FONT, LABEL_SCALE, 1)
        w, h = w + 2 * LABEL_PAD, h + base + 2 * LABEL_PAD
        choice = None
        for gap in (LABEL_GAP, 3 * LABEL_GAP):
            for sx, sy in ((1, -1), (1, 1), (-1, -1), (-1, 1)):
                x0 = int(round(cx + gap)) if sx > 0 else int(round(cx - gap)) - w
                y0 = int(round(cy - gap)) - h if sy < 0 else int(round(cy + gap))
                rect = (x0, y0, x0 + w, y0 + h)
                if x0 < 0 or y0 < 0 or rect[2] > size_px or rect[3] > size_px:
                    continue
                if all(rect[2] <= q[0] or q[2] <= rect[0] or rect[3] <= q[1] or q[3] <= rect[1] for q in placed):
                    choice = rect
                    break
            if choice is not None:
                break
        if choice is not None:
            placed.append(choice)
        out.append(choice)
    return out


def draw_bev(
    boxes: np.ndarray,
    colors: Sequence[tuple[int, int, int]],
    size_px: int = 800,
    range_m: float = 60.0,
    track_ids: ArrayLike | None = None,
) -> np.ndarray:
    """Bird's-eye view [size_px, size_px, 3] uint8 of the lidar frame, lidar y (forward) up.

    The lidar sits at the centre; rings every 10 m out to range_m; each box is its footprint
    with a line from the centre to the front; track IDs are written beside the boxes where they
    cover no other label (bev_label_boxes).
    """
    boxes = _check_boxes(boxes)
    colors = _check_colors(colors, len(boxes))
    img = np.full((size_px, size_px, 3), 24, np.uint8)
    ppm = size_px / (2.0 * range_m)
    centre = size_px / 2.0

    def px(xy: ArrayLike) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([centre + xy[..., 0] * ppm, centre - xy[..., 1] * ppm], axis=-1)

    for r in range(10, int(range_m) + 1, 10):
        cv2.circle(img, (int(centre), int(centre)), int(r * ppm), (70, 70, 70), 1, cv2.LINE_AA)
        cv2.putText(
            img,
            f"{r} m",
            (int(centre + r * ppm * 0.71) + 2, int(centre - r * ppm * 0.71)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.35,
            (110, 110, 110),
            1,
            cv2.LINE_AA,
        )
    ego = px([[0.0, 2.0], [-0.9, -1.5], [0.9, -1.5]]).astype(np.int32)
    cv2.fillPoly(img, [ego], (200, 200, 200), cv2.LINE_AA)
    corners = box_corners(boxes)
    for i, (corner, color) in enumerate(zip(corners, colors)):
        foot = px(corner[:4, :2])
        cv2.polylines(img, [np.round(foot).astype(np.int32)], True, color, 2, cv2.LINE_AA)
        c = px(boxes[i, :2])
        front = px(corner[[0, 1], :2].mean(axis=0))
        cv2.line(img, tuple(np.round(c).astype(int)), tuple(np.round(front).astype(int)), color, 2, cv2.LINE_AA)
    if track_ids is not None:
        texts = [str(int(t)) for t in np.asarray(track_ids).reshape(len(boxes))]
        for text, rect, color in zip(texts, bev_label_boxes(px(boxes[:, :2]), texts, size_px), colors):
            if rect is not None:  # a label that would cover another is left out
                base = cv2.getTextSize(text, LABEL_FONT, LABEL_SCALE, 1)[1]
                origin = (rect[0] + LABEL_PAD, rect[3] - LABEL_PAD - base)
                cv2.putText(img, text, origin, LABEL_FONT, LABEL_SCALE, color, 1, cv2.LINE_AA)
    cv2.putText(
        img, "BEV (lidar frame, forward up)", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (200, 200, 200), 1, cv2.LINE_AA
    )
    return img


def _caption(img: np.ndarray, text: str) -> None:
    cv2.rectangle(img, (0, 0), (12 + 11 * len(text), 28), (255, 255, 255), -1)
    cv2.putText(img, text, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)


MOSAIC_MAX_WIDTH = 2400  # pixels: a mosaic fitted to a screen stays readable


def fit_width(picture: np.ndarray, width: int) -> np.ndarray:
    """picture scaled down (never up, INTER_AREA) to at most `width` pixels wide."""
    if picture.shape[1] <= width:
        return picture
    height = int(round(picture.shape[0] * width / picture.shape[1]))
    return cv2.resize(picture, (width, height), interpolation=cv2.INTER_AREA)


def mosaic(
    camera_images: Sequence[np.ndarray],
    bev: np.ndarray,
    names: Sequence[str] | None = None,
    tile_width: int = 640,
    max_width: int = MOSAIC_MAX_WIDTH,
) -> np.ndarray:
    """Camera tiles in rows (the nuScenes layout for 6 cameras, else 3 a row) with the BEV at the right,
    a square as tall as the rows; the tiles shrink below tile_width so that it is at most max_width wide."""
    k = len(camera_images)
    layout = NUSCENES_LAYOUT if k == 6 else tuple(tuple(range(r, min(r + 3, k))) for r in range(0, k, 3))

    def tile_height(tw: int) -> int:
        return max(int(round(im.shape[0] * tw / im.shape[1])) for im in camera_images)

    while tile_width > 16 and 3 * tile_width + len(layout) * tile_height(tile_width) > max_width:
        tile_width -= 1
    tile_h = tile_height(tile_width)
    rows = []
    for row in layout:
        tiles = []
        for i in row:
            im = camera_images[i]
            t = np.zeros((tile_h, tile_width, 3), np.uint8)
            h = int(round(im.shape[0] * tile_width / im.shape[1]))
            t[:h] = cv2.resize(im, (tile_width, h), interpolation=cv2.INTER_AREA)
            if names is not None:
                _caption(t, names[i])
            tiles.append(t)
        tiles += [np.zeros((tile_h, tile_width, 3), np.uint8)] * (3 - len(tiles))
        rows.append(np.concatenate(tiles, axis=1))
    grid = np.concatenate(rows, axis=0)
    side = grid.shape[0]
    return np.concatenate([grid, cv2.resize(bev, (side, side), interpolation=cv2.INTER_AREA)], axis=1)


def render_views(
    images: Sequence[np.ndarray | None],
    lidar2img: np.ndarray,
    boxes: np.ndarray,
    track_ids: ArrayLike | None = None,
    labels: ArrayLike | None = None,
) -> tuple[list[np.ndarray], np.ndarray]:
    """One frame's views, each its own picture: the K camera images with box wireframes (lines
    about W / 500 pixels thick), and the BEV [800, 800, 3].

    images: K uint8 BGR; lidar2img: [K, 4, 4] to pixels of these images; boxes: [N, 10] lidar;
    track_ids, labels: [N] or None (colours by ID, else by label). Returns (K camera pictures, BEV).
    """
    boxes = _check_boxes(boxes)
    colors = box_colors(len(boxes), track_ids, labels)
    thickness = max(2, int(round(max((im.shape[1] for im in images if im is not None), default=1600) / 500)))
    return draw_cameras(images, lidar2img, boxes, colors, thickness), draw_bev(boxes, colors, track_ids=track_ids)


def render_frame(
    images: Sequence[np.ndarray | None],
    lidar2img: np.ndarray,
    boxes: np.ndarray,
    track_ids: ArrayLike | None = None,
    labels: ArrayLike | None = None,
    out_png: StrPath | None = None,
    names: Sequence[str] | None = None,
) -> np.ndarray:
    """One frame's mosaic: K camera images with box wireframes, and the BEV (render_views, then mosaic).

    images: K uint8 BGR; lidar2img: [K, 4, 4] to pixels of these images; boxes: [N, 10] lidar;
    track_ids, labels: [N] or None (colours by ID, else by label). Writes out_png if given.
    Returns the mosaic, uint8 [H, W, 3].
    """
    cams, bev = render_views(images, lidar2img, boxes, track_ids, labels)
    out = mosaic(cams, bev, names)
    if out_png is not None and not cv2.imwrite(str(out_png), out):
        raise ValueError(f"out_png: could not write {out_png}")
    return out


def with_caption_bar(picture: np.ndarray, caption: str, warn: bool = False) -> np.ndarray:
    """picture uint8 [H, W, 3] with a 40-pixel caption bar below it (red when warn): [H + 40, W, 3]."""
    bar = np.full((40, picture.shape[1], 3), (40, 40, 200) if warn else (40, 40, 40), np.uint8)
    cv2.putText(bar, caption, (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    return np.concatenate([picture, bar], axis=0)


def write_video(frames: Iterable[np.ndarray | StrPath], path: StrPath, fps: float = 2.0) -> int:
    """Write frames (uint8 BGR arrays or image paths) as an mp4v video; returns the frame count.

    Every frame must have the size of the first.
    """
    writer, size, count = None, None, 0
    try:
        for i, frame in enumerate(frames):
            img = cv2.imread(str(frame), cv2.IMREAD_COLOR) if isinstance(frame, (str, Path)) else np.asarray(frame)
            if img is None:
                raise ValueError(f"frames[{i}]: could not read {frame}")
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"frames[{i}]: expected uint8 [H, W, 3], got {img.dtype} {list(img.shape)}")
            if writer is None:
                size = (img.shape[1], img.shape[0])
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), float(fps), size)
                if not writer.isOpened():
                    raise ValueError(f"path: OpenCV cannot open an mp4v writer for {path}")
            if (img.shape[1], img.shape[0]) != size:
                raise ValueError(
                    f"frames[{i}]: expected size (W, H) = {size} as frames[0], got {(img.shape[1], img.shape[0])}"
                )
            writer.write(np.ascontiguousarray(img))
            count += 1
    finally:
        if writer is not None:
            writer.release()
    if count == 0:
        raise ValueError("frames: expected at least one frame, got none")
    return count
