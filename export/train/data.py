"""Training samples from a nuScenes-layout dataset (docs/model.md#data-and-augmentation), on the runtime's reader
(`runtime.dataset.NuScenesDataset`) and the runtime's preprocessing (`runtime.preprocess`).

Per keyframe: K camera images resized, cropped (bottom crop, the official policy), optionally
flipped and rotated, normalised exactly as the Session does; `projection_mat` = A · lidar2img
(A = R_theta · F · S) then · Rz(phi)^-1 for the BEV rotation; lidar2global · Rz^-1;
GT with num_lidar_pts > 0, label in 0..9, inside `gt_range` (BEV radius after rotation), NaN
velocities set to 0, yaw wrapped to [-pi, pi); depth targets of the lidar points under
the augmented projection before the BEV rotation.

Augmentation (docs/model.md#data-and-augmentation), one config per sequence group (drawn by the sampler's RNG):
  resize: factor on the test-time scale (official U(0.40, 0.47) / 0.44 ~ U(0.91, 1.07)),
  crop_x: U(0, 1) fraction of the free width, flip: bool, rot: image rotation (degrees),
  bev: BEV z-rotation (radians). Photometric distortion is not implemented (optional, CPU cost).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from runtime.boxes import BOX_CENTER, BOX_VELOCITY, BOX_VX, BOX_VY, BOX_VZ, BOX_X, BOX_Y, BOX_YAW
from runtime.dataset import DatasetError, NuScenesDataset
from runtime.errors import Sparse4DError
from runtime.preprocess import MEAN, STDINV, Preprocessor, augmentation_matrix, resize_crop_params, resized_size


class TrainDataError(Sparse4DError, ValueError):
    """A dataset that cannot be trained on (no scenes, no annotations): one line naming it."""


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the train-time augmentation (resize relative to the test scale)."""

    resize_lim: tuple[float, float] = (0.91, 1.07)
    flip: bool = True
    rot_lim_deg: tuple[float, float] = (-5.4, 5.4)
    bev_rot_lim: tuple[float, float] = (-0.3925, 0.3925)
    crop_lim: tuple[float, float] = (0.0, 1.0)  # horizontal crop position, as a fraction of the slack

    def draw(self, rng: np.random.Generator) -> dict:
        return {
            "resize": float(rng.uniform(*self.resize_lim)),
            "crop_x": float(rng.uniform(*self.crop_lim)),
            "flip": bool(self.flip and rng.integers(2) == 1),
            "rot": float(rng.uniform(*self.rot_lim_deg)),
            "bev": float(rng.uniform(*self.bev_rot_lim)),
        }


NO_AUG = {"resize": 1.0, "crop_x": 0.5, "flip": False, "rot": 0.0, "bev": 0.0}
# The ranges that always draw NO_AUG: test-time preprocessing (sparse4d-train --overfit).
NO_AUGMENT = AugmentConfig(
    resize_lim=(1.0, 1.0), flip=False, rot_lim_deg=(0.0, 0.0), bev_rot_lim=(0.0, 0.0), crop_lim=(0.5, 0.5)
)


@dataclass
class TrainSample:
    """One augmented keyframe.

    img [K, 3, H, W] float32 (normalised); projection_mat [K, 4, 4] float32; lidar2global [4, 4]
    float64 (rotated); timestamp float64 s; focal [K] float32 (fx · scale); gt_boxes [Ng, 10]
    float32 (x, y, z, l, w, h, yaw, vx, vy, vz); gt_labels [Ng] int64; gt_ids [Ng] int64;
    depth: one [K, H/s, W/s] float32 map per depth stride (-1 = no lidar point).
    """

    img: np.ndarray
    projection_mat: np.ndarray
    lidar2global: np.ndarray
    timestamp: float
    focal: np.ndarray
    gt_boxes: np.ndarray
    gt_labels: np.ndarray
    gt_ids: np.ndarray
    depth: list = field(default_factory=list)
    scene: str = ""
    token: str = ""


def rz4(phi: float) -> np.ndarray:
    """[4, 4] float64 counter-clockwise rotation about z."""
    c, s = math.cos(phi), math.sin(phi)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


def image_aug_matrix(
    scale: float, crop_x: float, crop_y: float, flip: bool, rot_deg: float, size: tuple[int, int]
) -> np.ndarray:
    """A = R_theta · F · S (image rotation · flip · scale and crop) as [4, 4] float64;
    size = (H, W) of the network input."""
    h, w = size
    a = augmentation_matrix(scale, crop_x, crop_y)
    if flip:
        f = np.eye(4)
        f[0, 0], f[0, 2] = -1.0, w
        a = f @ a
    if rot_deg:
        t = math.radians(rot_deg)
        c, s = math.cos(t), math.sin(t)
        r = np.eye(4)
        r[:2, :3] = [[c, s, w / 2 * (1 - c) - h / 2 * s], [-s, c, w / 2 * s + h / 2 * (1 - c)]]
        a = r @ a
    return a


def depth_maps(points: np.ndarray, lidar2img: np.ndarray, size: tuple[int, int], strides, max_depth: float = 60.0):
    """Depth targets (docs/model.md#data-and-augmentation): points [P, 3] lidar, lidar2img [K, 4, 4] network pixels ->
    one [K, H/s, W/s] float32 map per stride, -1 where no point; the nearest point wins a cell."""
    h, w = size
    out = [np.full((len(lidar2img), h // s, w // s), -1.0, dtype=np.float32) for s in strides]
    for k, m in enumerate(lidar2img):
        q = points @ m[:3, :3].T + m[:3, 3]
        d = q[:, 2]
        ok = d >= 0.1
        q, d = q[ok], d[ok]
        u, v = np.round(q[:, 0] / d), np.round(q[:, 1] / d)
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        u, v, d = u[ok].astype(np.int64), v[ok].astype(np.int64), np.clip(d[ok], 0.1, max_depth)
        order = np.argsort(-d, kind="stable")
        u, v, d = u[order], v[order], d[order]
        for level, s in enumerate(strides):
            out[level][k, v // s, u // s] = d  # later (nearer) writes win
    return out


class TrainDataset:
    """The keyframes of a split as training samples.

    frames: list of (scene name, sample token) in scene order and temporal order;
    scene_lengths: frames per scene; instance ids: every instance token of the split gets an
    int id in order of first appearance.
    """

    def __init__(
        self,
        dataroot,
        split: str | None = "train",
        input_size=(256, 704),
        depth_strides=(4, 8, 16),
        gt_range: float = 55.0,
        version: str | None = None,
        load_lidar: bool = True,
    ):
        try:
            self.ds = NuScenesDataset(dataroot, version=version, split=split)
        except DatasetError as exc:
            raise TrainDataError(str(exc).splitlines()[0]) from exc
        if not self.ds.scenes:
            raise TrainDataError(f"{dataroot}: split {split!r} has no scenes")
        if not self.ds.sample_annotation:
            raise TrainDataError(
                f"{dataroot}: sample_annotation.json has no annotations (a test split?); training needs GT boxes"
            )
        self.input_size = tuple(input_size)
        self.depth_strides = tuple(depth_strides)
        self.gt_range = float(gt_range)
        self.load_lidar = load_lidar
        self.frames: list[tuple[str, str]] = []
        self.scene_lengths: list[int] = []
        for scene in self.ds.scenes:
            self.frames += [(scene.name, tok) for tok in scene.sample_tokens]
            self.scene_lengths.append(len(scene.sample_tokens))
        self.instance_ids: dict[str, int] = {}
        for inst in self.ds.instance:  # table order: deterministic
            self.instance_ids.setdefault(inst, len(self.instance_ids))
        self._rigs: dict[str, object] = {}
        self._pre: dict[tuple, Preprocessor] = {}

    def __len__(self) -> int:
        return len(self.frames)

    def rig(self, scene: str):
        if scene not in self._rigs:
            self._rigs[scene] = self.ds.rig(scene, input_size=self.input_size)
        return self._rigs[scene]

    def all_gt_boxes(self) -> np.ndarray:
        """[M, 10] float64: every kept GT box of the split (num_lidar_pts > 0, label 0..9), for the k-means."""
        rows = []
        for scene, tok in self.frames:
            kf = self.ds.keyframe(tok, scene_name=scene)
            keep = (kf.gt.num_lidar_pts > 0) & (kf.gt.labels >= 0)
            rows.append(kf.gt.boxes[keep])
        boxes = np.concatenate(rows) if rows else np.zeros((0, 10))
        if len(boxes) == 0:
            raise TrainDataError(f"{self.ds.dataroot}: no annotated box with num_lidar_pts > 0 in a detection class")
        return boxes

    def _preprocessor(self, sizes: list[tuple[int, int]], aug: dict) -> tuple[Preprocessor, list[np.ndarray]]:
        """A Preprocessor whose resize/crop is the augmented one, and each camera's A [4, 4]."""
        key = (tuple(sizes), aug["resize"], aug["crop_x"])
        h, w = self.input_size
        mats = []
        params = []
        for size in sizes:
            scale0, _ = resize_crop_params(size, self.input_size)
            scale = scale0 * aug["resize"]
            new_h, new_w = resized_size(size, scale)
            x0 = int(aug["crop_x"] * max(0, new_w - w))
            y0 = new_h - h  # bottom crop (bot_pct_lim = (0, 0))
            params.append((scale, (x0, y0, x0 + w, y0 + h)))
            mats.append(image_aug_matrix(scale, x0, y0, aug["flip"], aug["rot"], self.input_size))
        pre = self._pre.get(key)
        if pre is None:
            pre = Preprocessor(len(sizes), self.input_size, sizes)
            pre.params = params
            if len(self._pre) > 64:
                self._pre.clear()
            self._pre[key] = pre
        return pre, mats

    def load(self, index: int, aug: dict | None = None) -> TrainSample:
        """The augmented sample of frame `index` (aug None: test-time preprocessing)."""
        aug = dict(NO_AUG if aug is None else aug)
        scene, tok = self.frames[index]
        kf = self.ds.keyframe(tok, scene_name=scene)
        images = kf.load_images()
        sizes = [tuple(im.shape[:2]) for im in images]
        pre, mats = self._preprocessor(sizes, aug)
        img = pre(images)[0].copy()  # [K, 3, H, W], the Session's preprocessing
        h, w = self.input_size
        if aug["flip"]:
            img = np.ascontiguousarray(img[..., ::-1])
        if aug["rot"]:
            t = aug["rot"]
            m = cv2.getRotationMatrix2D((w / 2, h / 2), t, 1.0)  # same map as R_theta
            black = (0.0 - MEAN) * STDINV  # a black pixel, normalised (RGB)
            for k in range(len(img)):
                for c in range(3):
                    img[k, c] = cv2.warpAffine(
                        img[k, c],
                        m,
                        (w, h),
                        flags=cv2.INTER_NEAREST,
                        borderMode=cv2.BORDER_CONSTANT,
                        borderValue=float(black[c]),
                    )
        lidar2img = np.stack(mats) @ kf.lidar2img  # [K, 4, 4] network pixels
        rig = self.rig(scene)
        focal = np.array([c.intrinsics[0, 0] * p[0] for c, p in zip(rig.cameras, pre.params)], dtype=np.float32)
        depth = []
        if self.load_lidar and self.depth_strides:
            pts = np.zeros((0, 3), np.float32)
            if kf.lidar_path is not None:
                pts = np.fromfile(kf.lidar_path, dtype=np.float32).reshape(-1, 5)[:, :3].astype(np.float64)
            depth = depth_maps(pts, lidar2img, self.input_size, self.depth_strides)
        # GT selection, then BEV rotation and the range filter (docs/model.md#data-and-augmentation).
        gt = kf.gt
        keep = (gt.num_lidar_pts > 0) & (gt.labels >= 0) & (gt.labels < 10)
        boxes = gt.boxes[keep].copy()
        labels = gt.labels[keep].astype(np.int64)
        ids = np.array([self.instance_ids[t] for t in gt.instance_tokens[keep]], dtype=np.int64)
        boxes[:, BOX_VELOCITY] = np.nan_to_num(boxes[:, BOX_VELOCITY], nan=0.0)
        rot = rz4(aug["bev"])
        if aug["bev"]:
            boxes[:, BOX_CENTER] = boxes[:, BOX_CENTER] @ rot[:3, :3].T
            boxes[:, BOX_YAW] += aug["bev"]
            boxes[:, BOX_VX : BOX_VY + 1] = boxes[:, BOX_VX : BOX_VY + 1] @ rot[:2, :2].T
            boxes[:, BOX_VZ] = boxes[:, BOX_VZ]
        boxes[:, BOX_YAW] = (boxes[:, BOX_YAW] + np.pi) % (2 * np.pi) - np.pi
        inside = np.hypot(boxes[:, BOX_X], boxes[:, BOX_Y]) <= self.gt_range
        inv = np.linalg.inv(rot)
        return TrainSample(
            img=img,
            projection_mat=(lidar2img @ inv).astype(np.float32),
            lidar2global=kf.lidar2global @ inv,
            timestamp=float(kf.timestamp),
            focal=focal,
            gt_boxes=boxes[inside].astype(np.float32),
            gt_labels=labels[inside],
            gt_ids=ids[inside],
            depth=depth,
            scene=scene,
            token=tok,
        )
