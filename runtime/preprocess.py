"""Camera image preprocessing for the network input (docs/model.md#the-preprocessing).

One implementation of the official test-time resize/crop and of mmcv ``imnormalize``:

- ``resize_crop_params`` gives the scale and the crop box of the official
  ``ResizeCropFlipImage`` in test mode;
- ``augmentation_matrix`` turns them into the 4x4 ``A`` of docs/model.md#the-projection-matrix
  (the Rig uses both);
- ``Preprocessor`` fills one preallocated ``[1, K, 3, H, W]`` float32 buffer per rig.

Resampling: the official pipeline resizes with PIL's default filter (BICUBIC,
Pillow >= 7). PIL is not a dependency here; we resize with ``cv2.resize`` and
``INTER_CUBIC``. The two are not the same filter: PIL widens its cubic kernel by
1/scale when it downsamples (an antialiasing filter), while OpenCV's INTER_CUBIC
always samples a fixed 4x4 neighbourhood, so their outputs differ a little, most on sharp
edges (measured: docs/performance.md#the-preprocessing-resize).
That is the only place where this preprocessing departs from the official
numerics. A source that already has the network size is only normalised, and
that is bit-exact with mmcv.

Across architectures: INTER_CUBIC's uint8 result is not bitwise the same on x86-64 and
aarch64 (OpenCV's SIMD paths round differently), while INTER_LINEAR_EXACT is bit-exact on
both by design. It is not the default (it would change the official numerics that the
golden parity tests check, and it is slower); ``SPARSE4D_RESIZE=linear_exact`` opts in
(read when a Preprocessor is made; docs/arm.md#bitwise-preprocessing-opt-in has the
differences and the cost).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .validate import check_size

# mmcv img_norm_cfg of the config (docs/model.md#the-preprocessing), RGB order.
MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)
STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)
# mmcv multiplies by the reciprocal, computed in float64 and applied in float32.
STDINV = (1.0 / STD.astype(np.float64)).astype(np.float32)
# cv2 stand-in for PIL's BICUBIC (see the module docstring).
INTERPOLATION = cv2.INTER_CUBIC
# SPARSE4D_RESIZE: the resize filter by name; "linear_exact" is bitwise the same on every architecture.
RESIZE_ENV = "SPARSE4D_RESIZE"
RESIZES = {"cubic": INTERPOLATION, "linear_exact": cv2.INTER_LINEAR_EXACT}


def resize_interpolation() -> int:
    """The cv2 interpolation SPARSE4D_RESIZE names (unset or empty: "cubic", the default);
    ValueError naming the choices otherwise."""
    name = os.environ.get(RESIZE_ENV, "").strip() or "cubic"
    if name not in RESIZES:
        raise ValueError(f"{RESIZE_ENV}: expected one of {', '.join(RESIZES)}, got {name!r}")
    return RESIZES[name]


@dataclass(frozen=True)
class CropPolicy:
    """Test-time crop policy of ``ResizeCropFlipImage``.

    bot_pct_lim: (lo, hi) fractions of the resized height cut from the bottom; the
    test-time crop keeps the rows ending at ``int((1 - mean(bot_pct_lim)) * newH)``.
    The Sparse4Dv3 config uses (0, 0): the crop is bottom-aligned.
    """

    bot_pct_lim: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        lim = tuple(float(v) for v in self.bot_pct_lim)
        if len(lim) != 2 or not all(0.0 <= v < 1.0 for v in lim):
            raise ValueError(f"CropPolicy.bot_pct_lim: expected two fractions in [0, 1), got {self.bot_pct_lim!r}")
        object.__setattr__(self, "bot_pct_lim", lim)


def resize_crop_params(
    source_size: tuple[int, int],
    input_size: tuple[int, int] = (256, 704),
    policy: CropPolicy = CropPolicy(),
) -> tuple[float, tuple[int, int, int, int]]:
    """Official test-time resize scale and crop box.

    source_size, input_size: (H, W) of the camera image and of the network input.
    Returns (scale, (crop_x, crop_y, crop_x + W, crop_y + H)): the image is resized
    to (int(W_src * scale), int(H_src * scale)) and then cropped to that box, in
    resized-image pixels. For 900x1600 -> 256x704: (0.44, (0, 140, 704, 396)).
    """
    h_src, w_src = check_size("source_size", source_size)
    h_net, w_net = check_size("input_size", input_size)
    scale = max(h_net / h_src, w_net / w_src)
    new_h, new_w = resized_size((h_src, w_src), scale)
    crop_y = int((1.0 - float(np.mean(policy.bot_pct_lim))) * new_h) - h_net
    crop_x = int(max(0, new_w - w_net) / 2)
    return scale, (crop_x, crop_y, crop_x + w_net, crop_y + h_net)


def resized_size(source_size: tuple[int, int], scale: float) -> tuple[int, int]:
    """(H, W) of the resized image before the crop, as the official int() truncation gives."""
    h_src, w_src = source_size
    return int(h_src * scale), int(w_src * scale)


def augmentation_matrix(scale: float, crop_x: float, crop_y: float) -> np.ndarray:
    """[4, 4] float64 image augmentation A (docs/model.md#the-projection-matrix): scale, then shift by -crop."""
    return np.array(
        [
            [scale, 0.0, -crop_x, 0.0],
            [0.0, scale, -crop_y, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
        dtype=np.float64,
    )


def normalize_into(out: np.ndarray, img: np.ndarray) -> None:
    """mmcv imnormalize(to_rgb=True) of a BGR image, written as CHW.

    out: [3, H, W] float32 (written); img: [H, W, 3] uint8 BGR.
    Per channel, in float32: (rgb - MEAN) * STDINV, bit-identical to
    ``(bgr[..., ::-1].astype(f32) - MEAN) * STDINV`` transposed to CHW.
    """
    for c in range(3):
        plane = out[c]
        np.copyto(plane, img[:, :, 2 - c], casting="unsafe")
        np.subtract(plane, MEAN[c], out=plane)
        np.multiply(plane, STDINV[c], out=plane)


class Preprocessor:
    """Resize, crop and normalise K camera images into one reused network input buffer.

    num_cams: K. input_size: (H, W) of the network input.
    source_sizes: (H, W) of each camera's images, K entries; None means every camera
    already delivers the network size (then only normalisation runs).
    policy: the test-time crop policy.

    Calling it returns ``self.buffer``, [1, K, 3, H, W] float32, which is
    **overwritten by the next call**: copy it if you keep it. ``camera_valid`` [K] bool
    says which cameras had an image in the last call; a missing camera (None) gets
    zeros in its slot.
    """

    def __init__(
        self,
        num_cams: int,
        input_size: tuple[int, int] = (256, 704),
        source_sizes: list[tuple[int, int]] | None = None,
        policy: CropPolicy = CropPolicy(),
    ):
        if not isinstance(num_cams, (int, np.integer)) or isinstance(num_cams, bool) or num_cams <= 0:
            raise ValueError(f"num_cams: expected a positive int, got {num_cams!r}")
        self.num_cams = int(num_cams)
        self.input_size = check_size("input_size", input_size)
        if source_sizes is None:
            source_sizes = [self.input_size] * self.num_cams
        if len(source_sizes) != self.num_cams:
            raise ValueError(
                f"source_sizes: expected {self.num_cams} entries (one per camera), got {len(source_sizes)}"
            )
        self.source_sizes = [check_size(f"source_sizes[{i}]", s) for i, s in enumerate(source_sizes)]
        self.policy = policy
        self.interpolation = resize_interpolation()
        h, w = self.input_size
        self.buffer = np.zeros((1, self.num_cams, 3, h, w), dtype=np.float32)
        self.camera_valid = np.zeros(self.num_cams, dtype=bool)
        # Per camera: (scale, crop box) and a reusable uint8 image of the network size.
        self.params = [resize_crop_params(s, self.input_size, policy) for s in self.source_sizes]
        self._resized: dict[
            tuple[int, int], np.ndarray
        ] = {}  # resized (H, W) -> uint8 scratch, shared by cameras of one size
        self._cropped = np.zeros((h, w, 3), dtype=np.uint8)

    def augmentation_matrices(self) -> np.ndarray:
        """[K, 4, 4] float64: each camera's A (docs/model.md#the-projection-matrix)."""
        return np.stack([augmentation_matrix(s, box[0], box[1]) for s, box in self.params])

    def _fit(self, i: int, img: np.ndarray) -> np.ndarray:
        """[H, W, 3] uint8 network-size view of camera i's image (resize + crop)."""
        scale, (x0, y0, x1, y1) = self.params[i]
        src_hw = self.source_sizes[i]
        new_hw = resized_size(src_hw, scale)
        if new_hw == src_hw:
            resized = img
        else:
            scratch = self._resized.get(new_hw)
            if scratch is None:
                scratch = self._resized[new_hw] = np.empty((*new_hw, 3), dtype=np.uint8)
            resized = cv2.resize(
                np.ascontiguousarray(img), (new_hw[1], new_hw[0]), dst=scratch, interpolation=self.interpolation
            )
        new_h, new_w = new_hw
        if x0 >= 0 and y0 >= 0 and x1 <= new_w and y1 <= new_h:
            return resized[y0:y1, x0:x1]
        # A crop box reaching outside the resized image: PIL's crop fills with black.
        out = self._cropped
        out.fill(0)
        sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, new_w), min(y1, new_h)
        if sx1 > sx0 and sy1 > sy0:
            out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = resized[sy0:sy1, sx0:sx1]
        return out

    def __call__(self, images: list[Any]) -> np.ndarray:
        """images: K uint8 BGR [H_src, W_src, 3] arrays, or None for a missing camera.

        Returns the reused buffer [1, K, 3, H, W] float32; sets ``camera_valid`` [K].
        """
        if len(images) != self.num_cams:
            raise ValueError(f"images: expected {self.num_cams} images (one per camera), got {len(images)}")
        for i, img in enumerate(images):
            if img is None:
                continue
            if not isinstance(img, np.ndarray):
                raise ValueError(f"images[{i}]: expected a numpy uint8 array or None, got {type(img).__name__}")
            if img.dtype != np.uint8:
                raise ValueError(f"images[{i}]: expected dtype uint8, got {img.dtype}")
            if img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"images[{i}]: expected shape [H, W, 3] (BGR), got {list(img.shape)}")
            if img.shape[:2] != self.source_sizes[i]:
                raise ValueError(f"images[{i}]: expected size (H, W) = {self.source_sizes[i]}, got {img.shape[:2]}")
        for i, img in enumerate(images):
            slot = self.buffer[0, i]
            self.camera_valid[i] = img is not None
            if img is None:
                slot.fill(0.0)
            else:
                normalize_into(slot, self._fit(i, img))
        return self.buffer
