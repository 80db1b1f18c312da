"""MediaPipe BlazePose (Apache-2.0), multi-person, on LiteRT, with our own pre/post-processing.

The two stock models from the mediapipe 0.10.21 wheel (:mod:`bundlebody.video.models`) run on the
``ai-edge-litert`` TFLite runtime (works with numpy 2; mediapipe itself is not needed). What MediaPipe's
graphs do around them is re-implemented here, following its calculators and graph options
(``pose_detection_cpu.pbtxt``, ``pose_detection_to_roi.pbtxt``, ``pose_landmark_by_roi_cpu.pbtxt``,
``tensors_to_pose_landmarks_and_segmentation.pbtxt`` and the Tasks ``pose_detector_graph``):

1. **Detector** (``pose_detection.tflite``, input 224x224 RGB in ``[-1, 1]``, the image letterboxed
   with black borders by one bilinear warp without anti-aliasing, as MediaPipe's ImageToTensorCalculator
   does: an anti-aliased resize scores people lower). Its 2254 SSD anchors are generated as ``SsdAnchorsCalculator`` does (5 layers,
   strides 8, 16, 32, 32, 32, aspect ratio 1 plus the interpolated one, fixed anchor size, so
   28*28*2 + 14*14*2 + 7*7*6 = 2254). Each anchor regresses a box (the *face* box) and 4 keypoints:
   0 mid-hip centre, 1 a point whose distance from 0 is the radius of a circle around the whole body
   and whose direction gives the body's rotation, 2 mid-shoulder centre, 3 the same for the upper body.
   Scores are ``sigmoid(clip(raw, -100, 100))``; coordinates are ``raw / 224 + anchor centre``.
   Overlapping detections are merged with *weighted* non-max suppression (IoU > 0.3: score-weighted mean
   of the boxes and keypoints, the best score kept).
2. **Alignment** (``AlignmentPointsRectsCalculator`` + ``RectTransformationCalculator``): a square
   region of interest centred on keypoint 0, side ``2 * |kp1 - kp0| * 1.25``, rotated by
   ``90deg - atan2(-(y1 - y0), x1 - x0)`` so that the body stands upright in the crop.
3. **Landmarks** (``pose_landmark_full.tflite``, input the 256x256 rotated crop in ``[0, 1]``, bilinear,
   border pixels replicated outside the image): 39
   landmarks ``(x, y, z, visibility, presence)`` (33 body + 6 auxiliary; visibility and presence through a
   sigmoid), a pose-presence flag (kept when >= 0.5), a 64x64x39 heatmap used to refine x, y
   (``RefineLandmarksFromHeatmapCalculator``, kernel 7, refine when the window's max sigmoid >= 0.5),
   then projected back into the image through the crop's rotation and scale.
4. **COCO-17**: BlazePose landmarks 0, 2, 5, 7, 8, 11..16, 23..28 (eye *centres* for the eyes), the
   landmark ``visibility`` as confidence. The person box spans the 33 body landmarks (clipped to the
   image); its score is ``detector score * presence flag``.

**Multi-person.** MediaPipe's solutions follow one person (or ``num_poses`` from one detector pass).
Here every detection above ``min_detection_score`` after NMS gets its own landmark pass. A result
is a duplicate of a better-scoring one (and dropped) when their keypoints nearly coincide (mean COCO-17
distance below 10% of the person's size), their boxes overlap by IoU > 0.5, or 80% of its box lies
inside the other's -- which also drops a real person almost hidden behind another.

**Agreement with MediaPipe.** On the full frame only (``tiles=False``), the 33 landmarks agree with
mediapipe 0.10.21's own legacy pipeline (``mp.solutions.pose``, static images, model_complexity 1) to
5.5-7 px mean, 11-16 px max on Pose2Sim frames with a ~700-1000 px tall person (the same frames, bit
for bit); the remaining difference comes from details of resampling and NMS not reproduced exactly.

**False people.** Two checks drop most wrong results: a region whose landmark-model hip centre
(auxiliary landmark 33) lies more than ``max_roi_shift`` (10%) of the region's side from the
detector's hip centre does not frame one whole person; a region rotated more than
``max_rotation_deg`` (150 deg) from upright is almost always a person seen upside-down by mistake
(gymnasts excepted: pass None). Measured on the three test videos: the true people had shifts below
0.09, the false ones mostly 0.1-0.15.

**Small people.** The detector sees the whole frame at 224 px and needs a person to be roughly a
third of that, so on its own it misses most people who are not close to the camera (the bystander in
Pose2Sim, both people in Sports2D, everybody in vtest.avi). With ``tiles`` (on by default) the detector
also runs on overlapping square tiles (side ``fraction`` x the short image side for each fraction given,
``tile_overlap`` overlap between neighbours), each letterboxed to 224 px, i.e. zoomed in ~1/fraction
times; detections from all views are mapped to the image and merged by (plain) NMS, and candidate
regions that overlap by IoU > 0.5 (as axis-aligned squares) get one landmark pass, not several. ``propagate=True`` additionally re-runs the landmark model
on the regions of the people found in the previous frame (MediaPipe's own tracking ROI, from the
auxiliary landmarks 33 and 34), which bridges frames where the detector misses someone; it makes the
detector stateful (``reset()`` between clips).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numba
import numpy as np

from bundlebody.errors import BundleBodyError
from bundlebody.video.detections import Detections

__all__ = [
    "BLAZEPOSE_TO_COCO17",
    "DEFAULT_TILES",
    "SMALL_PEOPLE_TILES",
    "BlazePoseDetector",
    "Person",
    "Roi",
    "decode_detections",
    "pose_detection_anchors",
    "refine_from_heatmap",
    "roi_from_alignment",
    "ssd_anchors",
    "weighted_nms",
]

BLAZEPOSE_TO_COCO17: tuple[int, ...] = (0, 2, 5, 7, 8, 11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28)
"""For each COCO-17 keypoint (``COCO17_NAMES`` order), its BlazePose landmark index."""

DETECTOR_SIZE = 224
LANDMARK_SIZE = 256
NUM_LANDMARKS = 39  # 33 body + 6 auxiliary
NUM_BODY_LANDMARKS = 33
_SCORE_CLIP = 100.0
_NMS_IOU = 0.3
_ROI_SCALE = 1.25
DEFAULT_DETECT_EVERY = 1
"""The person detector on every frame by default. Tracking mode (``detect_every=5``: people followed by their
landmarks between keyframes) finds as many people or more and detects 1.4-2.6x faster, but its accuracy on the
Pose2Sim check is not yet shown to be as good (docs/RESULTS.md, "BlazePose tracking mode"), so it is opt-in."""
def check_detect_every(value, where: str = "detect_every") -> int:
    """``detect_every`` as an int, or a BundleBodyError naming ``where`` unless it is a whole number from 1 to
    10,000 (the one check for the API, ``fit VIDEO``, ``detect`` and ``dataset build``)."""
    whole = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    if not whole or not math.isfinite(value) or not 1 <= value <= 10_000 or int(value) != value:
        raise BundleBodyError(f"must be a whole number from 1 to 10,000, got {value!r}", where=where)
    return int(value)


DEFAULT_WORKERS = 2
"""Model instances run side by side (each on its own thread; LiteRT releases the GIL while a model runs): the
tiles' detector passes and the people's landmark passes of a frame are shared between them. Two use both
cores of the reference machine (~1.9x the model throughput of one); the data engine, which already runs one clip
per core, uses one."""
DEFAULT_TILES: tuple[float, ...] = (0.6,)
"""Default tile grid(s): tiles of 0.6 x the short image side (zoom ~1.7x over the full frame)."""
SMALL_PEOPLE_TILES: tuple[float, ...] = (0.6, 0.35)
"""Adds a finer grid (0.35 x the short side) for people under ~15% of the image height."""


# --------------------------------------------------------------------------------------------------
# SSD anchors (SsdAnchorsCalculator, non-multiscale branch)


def _anchor_scale(min_scale: float, max_scale: float, index: int, count: int) -> float:
    if count == 1:
        return (min_scale + max_scale) * 0.5
    return min_scale + (max_scale - min_scale) * index / (count - 1.0)


def ssd_anchors(
    *,
    input_size: tuple[int, int] = (DETECTOR_SIZE, DETECTOR_SIZE),
    min_scale: float = 0.1484375,
    max_scale: float = 0.75,
    strides: tuple[int, ...] = (8, 16, 32, 32, 32),
    aspect_ratios: tuple[float, ...] = (1.0,),
    anchor_offset: tuple[float, float] = (0.5, 0.5),
    interpolated_scale_aspect_ratio: float = 1.0,
    reduce_boxes_in_lowest_layer: bool = False,
    fixed_anchor_size: bool = True,
) -> np.ndarray:
    """SSD anchors as MediaPipe's ``SsdAnchorsCalculator`` makes them: ``(N, 4)`` float32
    ``[x_center, y_center, w, h]`` normalised to the input. Defaults: the pose_detection options
    (N = 2254). Layers with the same stride share one grid, their anchors interleaved per cell."""
    height, width = input_size
    num_layers = len(strides)
    out: list[tuple[float, float, float, float]] = []
    layer = 0
    while layer < num_layers:
        heights: list[float] = []
        widths: list[float] = []
        ratios: list[float] = []
        scales: list[float] = []
        last = layer
        while last < num_layers and strides[last] == strides[layer]:
            scale = _anchor_scale(min_scale, max_scale, last, num_layers)
            if last == 0 and reduce_boxes_in_lowest_layer:
                ratios += [1.0, 2.0, 0.5]
                scales += [0.1, scale, scale]
            else:
                for ratio in aspect_ratios:
                    ratios.append(ratio)
                    scales.append(scale)
                if interpolated_scale_aspect_ratio > 0.0:
                    nxt = 1.0 if last == num_layers - 1 else _anchor_scale(min_scale, max_scale, last + 1, num_layers)
                    scales.append(math.sqrt(scale * nxt))
                    ratios.append(interpolated_scale_aspect_ratio)
            last += 1
        for ratio, scale in zip(ratios, scales):
            root = math.sqrt(ratio)
            heights.append(scale / root)
            widths.append(scale * root)
        fh = int(math.ceil(height / strides[layer]))
        fw = int(math.ceil(width / strides[layer]))
        for y in range(fh):
            for x in range(fw):
                for a in range(len(heights)):
                    cx = (x + anchor_offset[0]) / fw
                    cy = (y + anchor_offset[1]) / fh
                    if fixed_anchor_size:
                        out.append((cx, cy, 1.0, 1.0))
                    else:
                        out.append((cx, cy, widths[a], heights[a]))
        layer = last
    return np.asarray(out, dtype=np.float32)


_ANCHORS: np.ndarray | None = None


def pose_detection_anchors() -> np.ndarray:
    """The 2254 anchors of ``pose_detection.tflite`` (cached)."""
    global _ANCHORS
    if _ANCHORS is None:
        _ANCHORS = ssd_anchors()
    return _ANCHORS


# --------------------------------------------------------------------------------------------------
# Detector output decoding and weighted NMS


def decode_detections(
    raw_boxes: np.ndarray, raw_scores: np.ndarray, anchors: np.ndarray, min_score: float, scale: float = DETECTOR_SIZE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TensorsToDetectionsCalculator for pose_detection (``reverse_output_order``: x before y).

    Args:
        raw_boxes: ``(N, 12)`` raw regressions (box cx, cy, w, h, then 4 keypoints x, y).
        raw_scores: ``(N,)`` or ``(N, 1)`` logits.
        anchors: ``(N, 4)`` from :func:`ssd_anchors`.
    Returns:
        scores ``(M,)``, boxes ``(M, 4)`` ``[xmin, ymin, xmax, ymax]`` and keypoints ``(M, 4, 2)``, in
        normalised input coordinates, for the anchors with score >= ``min_score``.
    """
    raw_boxes = np.asarray(raw_boxes, dtype=np.float32).reshape(anchors.shape[0], -1)
    logits = np.clip(np.asarray(raw_scores, dtype=np.float64).reshape(-1), -_SCORE_CLIP, _SCORE_CLIP)
    scores = 1.0 / (1.0 + np.exp(-logits))
    keep = np.flatnonzero(scores >= min_score)
    r = raw_boxes[keep]
    a = anchors[keep]
    cx = r[:, 0] / scale * a[:, 2] + a[:, 0]
    cy = r[:, 1] / scale * a[:, 3] + a[:, 1]
    w = r[:, 2] / scale * a[:, 2]
    h = r[:, 3] / scale * a[:, 3]
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    kp = r[:, 4:12].reshape(-1, 4, 2)
    kp = kp / scale * a[:, None, 2:4] + a[:, None, 0:2]
    return scores[keep].astype(np.float32), boxes.astype(np.float32), kp.astype(np.float32)


def _iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    x1 = np.maximum(box[0], boxes[:, 0])
    y1 = np.maximum(box[1], boxes[:, 1])
    x2 = np.minimum(box[2], boxes[:, 2])
    y2 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    union = area + areas - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def weighted_nms(
    scores: np.ndarray, boxes: np.ndarray, keypoints: np.ndarray, iou_threshold: float = _NMS_IOU, weighted: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MediaPipe's NonMaxSuppressionCalculator (IoU, ``WEIGHTED``): take the best remaining detection,
    gather every remaining one overlapping it by IoU > ``iou_threshold`` (itself included) and output
    their score-weighted mean box and keypoints with the best score; repeat. ``weighted=False``: plain
    NMS (the best one kept unchanged)."""
    order = np.argsort(-scores, kind="stable")
    remaining = order
    out_s, out_b, out_k = [], [], []
    while remaining.size:
        best = remaining[0]
        overlap = _iou(boxes[best], boxes[remaining]) > iou_threshold
        overlap[0] = True
        group = remaining[overlap]
        remaining = remaining[~overlap]
        if weighted:
            w = scores[group][:, None]
            total = float(w.sum())
            out_b.append((boxes[group] * w).sum(0) / total)
            out_k.append((keypoints[group] * w[:, :, None]).sum(0) / total)
        else:
            out_b.append(boxes[best])
            out_k.append(keypoints[best])
        out_s.append(scores[best])
    if not out_s:
        return np.zeros(0, np.float32), np.zeros((0, 4), np.float32), np.zeros((0,) + keypoints.shape[1:], np.float32)
    return np.asarray(out_s, np.float32), np.asarray(out_b, np.float32), np.asarray(out_k, np.float32)


# --------------------------------------------------------------------------------------------------
# Regions of interest


@dataclass(frozen=True)
class Roi:
    """A rotated square in image pixels: centre, side, rotation (radians; 0 = upright)."""

    cx: float
    cy: float
    size: float
    rotation: float

    def matrix(self, out_size: int) -> np.ndarray:
        """``(2, 3)`` affine map from crop pixels (continuous, ``[0, out_size]``) to image pixels."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        k = self.size / out_size
        a = np.array([[c * k, -s * k], [s * k, c * k]])
        t = np.array([self.cx, self.cy]) - a @ np.array([out_size / 2, out_size / 2])
        return np.concatenate([a, t[:, None]], axis=1)

    def square(self) -> np.ndarray:
        """``(4,)`` ``[x1, y1, x2, y2]`` px: the axis-aligned square of side ``size`` at the centre (rotation
        ignored), the box by which two regions are told to frame the same person."""
        half = self.size / 2
        return np.array([self.cx - half, self.cy - half, self.cx + half, self.cy + half])

    def project(self, xy_norm: np.ndarray) -> np.ndarray:
        """Points normalised to the crop (``[0, 1]``) -> image pixels (LandmarkProjectionCalculator)."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        x = (xy_norm[..., 0] - 0.5) * self.size
        y = (xy_norm[..., 1] - 0.5) * self.size
        return np.stack([self.cx + c * x - s * y, self.cy + s * x + c * y], axis=-1)


def _normalize_radians(angle: float) -> float:
    return angle - 2 * math.pi * math.floor((angle + math.pi) / (2 * math.pi))


def roi_from_alignment(center: np.ndarray, scale_point: np.ndarray, scale: float = _ROI_SCALE) -> Roi:
    """AlignmentPointsRectsCalculator (target angle 90deg) + RectTransformationCalculator(``scale``,
    ``square_long``), in pixels: centre ``center``, side ``2 * |scale_point - center| * scale``."""
    x0, y0 = float(center[0]), float(center[1])
    x1, y1 = float(scale_point[0]), float(scale_point[1])
    size = 2.0 * math.hypot(x1 - x0, y1 - y0) * scale
    rotation = _normalize_radians(math.pi / 2 - math.atan2(-(y1 - y0), x1 - x0))
    return Roi(x0, y0, size, rotation)


# --------------------------------------------------------------------------------------------------
# Landmark post-processing


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -80.0, 80.0)))


def refine_from_heatmap(
    xy: np.ndarray, heatmap: np.ndarray, kernel_size: int = 7, min_confidence: float = 0.5
) -> np.ndarray:
    """RefineLandmarksFromHeatmapCalculator: ``xy (L, 2)`` normalised to the crop, ``heatmap (h, w, L)``
    raw logits -> refined ``xy``: the sigmoid-weighted mean cell (``col / w``, ``row / h``, as MediaPipe)
    in a ``kernel_size`` window around each landmark, where the window's max sigmoid >= ``min_confidence``."""
    hm_h, hm_w, _ = heatmap.shape
    out = np.array(xy, dtype=np.float32, copy=True)
    offset = (kernel_size - 1) // 2
    for i in range(out.shape[0]):
        col = int(out[i, 0] * hm_w)
        row = int(out[i, 1] * hm_h)
        if not (0 <= col < hm_w and 0 <= row < hm_h):
            continue
        r0, r1 = max(0, row - offset), min(hm_h, row + offset + 1)
        c0, c1 = max(0, col - offset), min(hm_w, col + offset + 1)
        conf = _sigmoid(heatmap[r0:r1, c0:c1, i].astype(np.float64))
        total = conf.sum()
        if total > 0 and conf.max() >= min_confidence:
            rows, cols = np.mgrid[r0:r1, c0:c1]
            out[i, 0] = (cols * conf).sum() / hm_w / total
            out[i, 1] = (rows * conf).sum() / hm_h / total
    return out


@dataclass(frozen=True, eq=False)
class Person:
    """One BlazePose result in image pixels.

    Attributes:
        landmarks: ``(39, 5)`` ``[x, y, z, visibility, presence]``; x, y in pixels, z in pixels
            (relative depth scaled like x); rows 33..38 are the auxiliary landmarks.
        score: detector score times the pose-presence flag.
        presence: the landmark model's pose-presence flag.
        roi: the crop the landmarks were computed in.
        world: ``(39, 3)`` metric 3D landmarks (hip-centred, metres), as the model gives them.
    """

    landmarks: np.ndarray
    score: float
    presence: float
    roi: Roi
    world: np.ndarray = field(repr=False)

    def coco17(self) -> np.ndarray:
        """``(17, 3)`` COCO-17 ``[x, y, visibility]``."""
        lm = self.landmarks[list(BLAZEPOSE_TO_COCO17)]
        return np.concatenate([lm[:, :2], lm[:, 3:4]], axis=1).astype(np.float32)

    def box(self, width: int, height: int) -> np.ndarray:
        """``(5,)`` ``[x1, y1, x2, y2, score]`` spanning the 33 body landmarks, clipped to the image."""
        xy = self.landmarks[:NUM_BODY_LANDMARKS, :2]
        x1, y1 = np.clip(xy.min(0), 0, [width, height])
        x2, y2 = np.clip(xy.max(0), 0, [width, height])
        return np.array([x1, y1, x2, y2, self.score], np.float32)

    def aux_roi(self) -> Roi:
        """MediaPipe's ROI for the next frame (PoseLandmarksToRoi: auxiliary landmarks 33 -> 34)."""
        return roi_from_alignment(self.landmarks[33, :2], self.landmarks[34, :2])


# --------------------------------------------------------------------------------------------------
# The detector


def _interpreter(path: Path, threads: int):
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError:
        raise BundleBodyError(
            "the LiteRT runtime is not installed: pip install ai-edge-litert==2.3.0", where="BlazePose"
        ) from None
    try:
        with _quiet_stderr():  # LiteRT prints "INFO: Created TensorFlow Lite XNNPACK delegate" on fd 2
            interpreter = Interpreter(model_path=str(path), num_threads=max(1, int(threads)))
            interpreter.allocate_tensors()
    except Exception as e:  # noqa: BLE001 - LiteRT raises ValueError/RuntimeError of its own
        raise BundleBodyError(f"LiteRT cannot load the model: {e}", where=str(path)) from None
    return interpreter


class _quiet_stderr:
    """Silence the process's file descriptor 2 (C++ logging) for the duration of a ``with`` block."""

    def __enter__(self):
        import sys

        self._saved = None
        try:
            sys.stderr.flush()
            self._saved = os.dup(2)
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 2)
            os.close(devnull)
        except OSError:  # pragma: no cover - no fd 2 (embedded interpreters)
            self._saved = None
        return self

    def __exit__(self, *exc) -> None:
        if self._saved is not None:
            os.dup2(self._saved, 2)
            os.close(self._saved)


def warp_affine_replicate(image: np.ndarray, matrix: np.ndarray, size: int) -> np.ndarray:
    """``(size, size, C)`` float32 crop of ``image`` (H, W, C): output pixel centre ``(u + 0.5, v + 0.5)``
    samples the image at ``matrix @ (u + 0.5, v + 0.5, 1)`` (continuous pixel coordinates), bilinearly,
    with coordinates clamped to the image (cv2.warpAffine with INTER_LINEAR and BORDER_REPLICATE).
    The loop is compiled by numba (a third of the detector's time was this warp in NumPy)."""
    h, w = image.shape[:2]
    c = image.shape[2] if image.ndim == 3 else 1
    image = image.reshape(h, w, c)
    if h < 2 or w < 2:
        image = np.pad(image, ((0, max(0, 2 - h)), (0, max(0, 2 - w)), (0, 0)), mode="edge")
    m = np.asarray(matrix, dtype=np.float64)[:2, :3]
    out = np.empty((int(size), int(size), c), np.float32)
    _warp(np.ascontiguousarray(image), m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2], out)
    return out


@numba.njit(cache=True, nogil=True)
def _warp(image, a, b, c, d, e, f, out) -> None:  # pragma: no cover - compiled
    h, w, channels = image.shape
    size = out.shape[0]
    for v in range(size):
        gv = v + 0.5
        for u in range(size):
            gu = u + 0.5
            x = min(max(a * gu + b * gv + (c - 0.5), 0.0), w - 1.0)
            y = min(max(d * gu + e * gv + (f - 0.5), 0.0), h - 1.0)
            x0 = min(int(x), w - 2)  # x >= 0, so the cast is floor
            y0 = min(int(y), h - 2)
            fx = x - x0
            fy = y - y0
            for k in range(channels):
                top = image[y0, x0, k] * (1.0 - fx) + image[y0, x0 + 1, k] * fx
                bottom = image[y0 + 1, x0, k] * (1.0 - fx) + image[y0 + 1, x0 + 1, k] * fx
                out[v, u, k] = top * (1.0 - fy) + bottom * fy


@dataclass(frozen=True)
class _View:
    """A detector view: the image rectangle ``(x0, y0, x0 + w, y0 + h)`` letterboxed into 224 x 224."""

    x0: float
    y0: float
    w: float
    h: float


def tile_views(width: int, height: int, fraction: float, overlap: float) -> list[_View]:
    """Overlapping square tiles of side ``fraction * min(width, height)`` covering the image."""
    side = max(1.0, fraction * min(width, height))
    step = side * (1.0 - overlap)

    def starts(length: float) -> list[float]:
        if side >= length:
            return [0.0]
        n = int(math.ceil((length - side) / step)) + 1
        return [float(v) for v in np.linspace(0.0, length - side, n)]

    return [_View(x, y, min(side, width), min(side, height)) for y in starts(height) for x in starts(width)]


class BlazePoseDetector:
    """Multi-person BlazePose on LiteRT (see the module docstring); a :class:`~bundlebody.video.detect.Detector`.

    Args:
        min_detection_score: detector score threshold (MediaPipe's ``min_detection_confidence``, 0.5).
        min_presence: pose-presence threshold of the landmark model (0.5).
        tiles: also run the detector on overlapping square tiles, one grid per value: the tile side as a
            fraction of the short image side (``True``: ``DEFAULT_TILES`` = (0.6,); ``SMALL_PEOPLE_TILES``
            = (0.6, 0.35) for crowds of small people; ``False``: the full frame only).
        tile_overlap: overlap of neighbouring tiles (fraction of the tile side).
        propagate: also re-run the landmark model on the previous frame's people (stateful).
        detect_every: run the person detector (and its tiles) on every ``detect_every``-th frame only; in
            the frames between, each person of the previous frame is followed by the landmark model on the
            region its landmarks predict (MediaPipe's tracking mode, for several people), and the detector
            runs at once whenever a followed person is lost (1: the detector on every frame). Stateful.
        max_roi_shift: drop a person whose landmark model puts the hip centre (auxiliary landmark 33)
            farther than this x the ROI side from the ROI's centre (a region that does not hold one
            whole person; None: keep all).
        max_rotation_deg: drop detections whose ROI is rotated more than this from upright (nearly all
            upside-down detections are false; None: keep all).
        max_people: keep at most this many people (highest scores), None = all.
        refine: refine landmarks with the heatmap (MediaPipe does).
        threads: LiteRT threads per model.
        workers: model instances run side by side on their own threads (:data:`DEFAULT_WORKERS`); the
            results are the same for any number (the views and people of a frame are split between them and
            put back in order).
        model_files: ``{"detector": path, "landmarks": path}``; default: :func:`blazepose_model_files`.
    """

    name = "blazepose"

    def __init__(
        self,
        *,
        min_detection_score: float = 0.5,
        min_presence: float = 0.5,
        tiles: bool | Sequence[float] = True,
        tile_overlap: float = 0.25,
        propagate: bool = False,
        detect_every: int = DEFAULT_DETECT_EVERY,
        max_roi_shift: float | None = 0.1,
        max_rotation_deg: float | None = 150.0,
        max_people: int | None = None,
        refine: bool = True,
        threads: int = 1,
        workers: int = DEFAULT_WORKERS,
        model_files: dict[str, str | os.PathLike[str]] | None = None,
    ) -> None:
        if tiles is True:
            tiles = DEFAULT_TILES
        elif tiles is False or tiles is None:
            tiles = ()
        tiles = tuple(float(f) for f in tiles)
        if any(not 0.0 < f < 1.0 for f in tiles):
            raise BundleBodyError(f"tile fractions must be in (0, 1), got {list(tiles)}", where="BlazePose")
        if not 0.0 <= tile_overlap < 1.0:
            raise BundleBodyError(f"tile_overlap must be in [0, 1), got {tile_overlap}", where="BlazePose")
        detect_every = check_detect_every(detect_every, where="BlazePose detect_every")
        if isinstance(workers, bool) or int(workers) != workers or not 1 <= workers <= 64:
            raise BundleBodyError(f"workers must be a whole number from 1 to 64, got {workers!r}", where="BlazePose")
        if model_files is None:
            from bundlebody.video.models import blazepose_model_files

            model_files = blazepose_model_files()
        self.min_detection_score = float(min_detection_score)
        self.min_presence = float(min_presence)
        self.tiles = tiles
        self.tile_overlap = float(tile_overlap)
        self.propagate = bool(propagate)
        self.detect_every = int(detect_every)
        self.max_roi_shift = None if max_roi_shift is None else float(max_roi_shift)
        self.max_rotation = None if max_rotation_deg is None else math.radians(float(max_rotation_deg))
        self.max_people = max_people
        self.refine = bool(refine)
        self._detectors = [_interpreter(Path(model_files["detector"]), threads) for _ in range(int(workers))]
        self._landmark_models = [_interpreter(Path(model_files["landmarks"]), threads) for _ in range(int(workers))]
        self._detector, self._landmarks = self._detectors[0], self._landmark_models[0]
        self._pool = None
        self._det_in = self._detector.get_input_details()[0]["index"]
        outs = {d["name"]: d for d in self._detector.get_output_details()}
        by_shape = {tuple(d["shape"][-1:]): d["index"] for d in outs.values()}
        self._det_boxes, self._det_scores = by_shape[(12,)], by_shape[(1,)]
        self._lm_in = self._landmarks.get_input_details()[0]["index"]
        self._lm_out = self._landmark_outputs()
        self._previous: list[Person] = []
        self._since_detector = 0
        self.stats = {"detector_runs": 0, "landmark_runs": 0}

    def _landmark_outputs(self) -> dict[str, int]:
        found: dict[str, int] = {}
        for d in self._landmarks.get_output_details():
            shape = tuple(int(v) for v in d["shape"])
            if shape == (1, NUM_LANDMARKS * 5):
                found["landmarks"] = d["index"]
            elif shape == (1, 1):
                found["flag"] = d["index"]
            elif len(shape) == 4 and shape[-1] == NUM_LANDMARKS:
                found["heatmap"] = d["index"]
            elif shape == (1, NUM_LANDMARKS * 3):
                found["world"] = d["index"]
        missing = {"landmarks", "flag", "heatmap", "world"} - set(found)
        if missing:
            raise BundleBodyError(f"unexpected landmark model outputs (missing {sorted(missing)})", where="BlazePose")
        return found

    def reset(self) -> None:
        self._previous = []
        self._since_detector = 0

    # ---------------------------------------------------------------------------------- detector

    def _shared(self, run, items: list, *context) -> list:
        """``[run(model_index, item, *context) for item in items]``, the items split between the workers' model
        instances (worker k takes items k, k + W, ...) and run on their threads; results in the items' order."""
        workers = len(self._detectors)
        if workers == 1 or len(items) < 2:
            return [run(0, item, *context) for item in items]
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(workers, thread_name_prefix="blazepose")
        share = min(workers, len(items))
        futures = [self._pool.submit(lambda k: [run(k, item, *context) for item in items[k::share]], k) for k in range(share)]
        parts = [f.result() for f in futures]
        out = [None] * len(items)
        for k, part in enumerate(parts):
            out[k::share] = part
        return out

    def close(self) -> None:
        """Stop the worker threads (they also stop with the process)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _run_detector(self, k: int, view: _View, image) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Detections in one view, on model instance ``k`` -> scores (M,), face boxes (M, 4) px, alignment
        keypoints (M, 4, 2) px."""
        from PIL import Image

        # Letterbox as ImageToTensorCalculator (keep_aspect_ratio, BORDER_ZERO): one bilinear warp (PIL fills
        # outside the image with black), no anti-aliasing (the model expects it: scores are higher than with an anti-aliased resize).
        scale = DETECTOR_SIZE / max(view.w, view.h)
        pad_x = (DETECTOR_SIZE - view.w * scale) / 2
        pad_y = (DETECTOR_SIZE - view.h * scale) / 2
        data = (1 / scale, 0.0, view.x0 - pad_x / scale, 0.0, 1 / scale, view.y0 - pad_y / scale)
        canvas = image.transform((DETECTOR_SIZE, DETECTOR_SIZE), Image.Transform.AFFINE, data, Image.Resampling.BILINEAR)
        tensor = np.asarray(canvas, dtype=np.float32)[None] / 127.5 - 1.0
        model = self._detectors[k]
        model.set_tensor(self._det_in, tensor)
        model.invoke()
        raw_boxes = model.get_tensor(self._det_boxes)[0].copy()
        raw_scores = model.get_tensor(self._det_scores)[0].copy()
        scores, boxes, kps = decode_detections(raw_boxes, raw_scores, pose_detection_anchors(), self.min_detection_score)
        scores, boxes, kps = weighted_nms(scores, boxes, kps)

        def to_px(x, y):
            return view.x0 + (x * DETECTOR_SIZE - pad_x) / scale, view.y0 + (y * DETECTOR_SIZE - pad_y) / scale

        kx, ky = to_px(kps[..., 0], kps[..., 1])
        bx1, by1 = to_px(boxes[:, 0], boxes[:, 1])
        bx2, by2 = to_px(boxes[:, 2], boxes[:, 3])
        return scores, np.stack([bx1, by1, bx2, by2], 1), np.stack([kx, ky], -1)

    def views(self, width: int, height: int) -> list[_View]:
        """The full frame, plus the tiles when ``tiles`` is on."""
        views = [_View(0.0, 0.0, float(width), float(height))]
        for fraction in self.tiles:
            tiles = tile_views(width, height, fraction, self.tile_overlap)
            if len(tiles) > 1:
                views += tiles
        return views

    def detect_rois(self, frame: np.ndarray) -> list[tuple[float, Roi]]:
        """Detector pass(es) over the views -> ``(score, roi)`` per person candidate."""
        from PIL import Image

        height, width = frame.shape[:2]
        image = Image.fromarray(frame)
        views = self.views(width, height)
        found = self._shared(self._run_detector, views, image)
        self.stats["detector_runs"] += len(views)
        all_s, all_b, all_k = (list(column) for column in zip(*found))
        scores = np.concatenate(all_s)
        if scores.size == 0:
            return []
        scores, _, kps = weighted_nms(scores, np.concatenate(all_b), np.concatenate(all_k), weighted=False)
        rois = [roi_from_alignment(k[0], k[1]) for k in kps]
        if len(rois) > 1:  # the same person seen in several views: one landmark pass is enough
            squares = np.stack([r.square() for r in rois])
            scores, _, picked = weighted_nms(scores, squares, np.arange(len(rois), dtype=np.float32)[:, None], 0.5, weighted=False)
            rois = [rois[int(i)] for i in picked[:, 0]]
        return list(zip((float(v) for v in scores), rois))

    # ---------------------------------------------------------------------------------- landmarks

    def _crop(self, frame: np.ndarray, roi: Roi) -> np.ndarray:
        """The ROI warped to 256 x 256 RGB, bilinear, edge pixels replicated outside the image (as
        MediaPipe's ImageToTensorCalculator with its default BORDER_REPLICATE)."""
        return warp_affine_replicate(frame, roi.matrix(LANDMARK_SIZE), LANDMARK_SIZE)

    def landmarks_in(self, frame: np.ndarray, roi: Roi, score: float) -> Person | None:
        """Run the landmark model in ``roi`` of an RGB frame; None when the pose is absent or implausible."""
        person, ran = self._landmarks_on(0, (score, roi), frame)
        self.stats["landmark_runs"] += ran
        return person

    def _landmarks_on(self, k: int, candidate: tuple[float, Roi], frame: np.ndarray) -> tuple[Person | None, bool]:
        """:meth:`landmarks_in` on model instance ``k``; also whether the model ran."""
        score, roi = candidate
        if not (roi.size > 4 and math.isfinite(roi.size) and math.isfinite(roi.cx) and math.isfinite(roi.cy)):
            return None, False
        if self.max_rotation is not None and abs(roi.rotation) > self.max_rotation:
            return None, False
        tensor = self._crop(frame, roi)[None] * np.float32(1 / 255.0)
        model = self._landmark_models[k]
        model.set_tensor(self._lm_in, tensor)
        model.invoke()
        flag = float(np.asarray(model.get_tensor(self._lm_out["flag"])).reshape(-1)[0])
        if flag < self.min_presence:
            return None, True
        raw = np.asarray(model.get_tensor(self._lm_out["landmarks"]), np.float32).reshape(NUM_LANDMARKS, 5)
        xy = raw[:, :2] / LANDMARK_SIZE
        if self.refine:
            heatmap = np.asarray(model.get_tensor(self._lm_out["heatmap"]), np.float32)[0]
            xy = refine_from_heatmap(xy, heatmap)
        out = np.empty((NUM_LANDMARKS, 5), np.float32)
        out[:, :2] = roi.project(xy)
        out[:, 2] = raw[:, 2] / LANDMARK_SIZE * roi.size
        out[:, 3] = _sigmoid(raw[:, 3])
        out[:, 4] = _sigmoid(raw[:, 4])
        if self.max_roi_shift is not None:
            shift = math.hypot(float(out[33, 0]) - roi.cx, float(out[33, 1]) - roi.cy) / roi.size
            if shift > self.max_roi_shift:
                return None, True
        world = np.asarray(model.get_tensor(self._lm_out["world"]), np.float32).reshape(NUM_LANDMARKS, 3).copy()
        return Person(out, float(score) * flag, flag, roi, world), True

    def _landmarks_all(self, frame: np.ndarray, candidates: list[tuple[float, Roi]]) -> list[Person]:
        """The landmark model in every candidate ``(score, roi)`` (shared between the workers); the people found."""
        found = self._shared(self._landmarks_on, candidates, frame)
        self.stats["landmark_runs"] += sum(ran for _, ran in found)
        return [p for p, _ in found if p is not None]

    # ---------------------------------------------------------------------------------- per frame

    def detect_people(self, frame: np.ndarray) -> list[Person]:
        """All people in one RGB frame, best score first, duplicates removed."""
        frame = np.ascontiguousarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise BundleBodyError(
                f"frames must be (H, W, 3) uint8 RGB arrays, got {frame.shape} {frame.dtype}", where="BlazePose"
            )
        keyframe = self.detect_every == 1 or not self._previous or self._since_detector + 1 >= self.detect_every
        follow = self.propagate or self.detect_every > 1
        followed = [(p.score, p.aux_roi()) for p in self._previous] if follow else []
        if keyframe:  # the detector's regions, and the followed people it missed
            detected = self.detect_rois(frame)
            candidates = detected + _apart(followed, [roi for _, roi in detected])
            self._since_detector = 0
        else:
            candidates = followed
            self._since_detector += 1
        people = self._landmarks_all(frame, candidates)
        if not keyframe and len(people) < len(followed):  # somebody was lost: look for them among everyone
            people += self._landmarks_all(frame, _apart(self.detect_rois(frame), [p.roi for p in people]))
            self._since_detector = 0
        people = _dedupe(people, frame.shape[1], frame.shape[0])
        if self.max_people is not None:
            people = people[: int(self.max_people)]
        self._previous = people
        return people

    def detect(self, frame: np.ndarray | None, index: int = 0) -> Detections:
        if frame is None:
            raise BundleBodyError("BlazePose needs the frame's pixels", where=f"frame {index}")
        height, width = frame.shape[:2]
        people = self.detect_people(frame)
        if not people:
            return Detections.empty()
        return Detections(
            np.stack([p.box(width, height) for p in people]), np.stack([p.coco17() for p in people])
        )


def _apart(candidates: list[tuple[float, Roi]], regions: list[Roi], iou: float = 0.5) -> list[tuple[float, Roi]]:
    """The ``(score, roi)`` candidates whose region does not frame somebody already framed by one of ``regions``
    (their axis-aligned squares overlap by IoU > ``iou``, the rule that merges the views' candidates in
    :meth:`BlazePoseDetector.detect_rois`): one landmark pass per person, not one per way of finding them."""
    if not candidates or not regions:
        return list(candidates)
    known = np.stack([r.square() for r in regions])
    return [c for c in candidates if float(_iou(c[1].square(), known).max()) <= iou]


def _dedupe(
    people: list[Person],
    width: int,
    height: int,
    keypoint_threshold: float = 0.1,
    iou_threshold: float = 0.5,
    inside_threshold: float = 0.8,
) -> list[Person]:
    """Drop a person that duplicates a better-scoring one: its COCO-17 keypoints lie, on average, within
    ``keypoint_threshold`` x its size of the other's, or its box overlaps the other's by IoU >
    ``iou_threshold``, or more than ``inside_threshold`` of its box lies inside the other's. (The box
    rules also drop a real person mostly hidden behind another one.)"""
    people = sorted(people, key=lambda p: -p.score)
    kept: list[Person] = []
    boxes: list[np.ndarray] = []
    for p in people:
        kp = p.coco17()[:, :2]
        size = max(float(np.ptp(kp[:, 0])), float(np.ptp(kp[:, 1])), 1.0)
        box = p.box(width, height)[:4]
        if kept:
            others = np.asarray(boxes)
            inter = np.clip(np.minimum(box[2], others[:, 2]) - np.maximum(box[0], others[:, 0]), 0, None) * np.clip(
                np.minimum(box[3], others[:, 3]) - np.maximum(box[1], others[:, 1]), 0, None
            )
            area = max(float((box[2] - box[0]) * (box[3] - box[1])), 1e-6)
            if float(_iou(box, others).max()) > iou_threshold or float(inter.max()) / area > inside_threshold:
                continue
        if any(float(np.linalg.norm(kp - q.coco17()[:, :2], axis=1).mean()) < keypoint_threshold * size for q in kept):
            continue
        kept.append(p)
        boxes.append(box)
    return kept
