"""BlazePose's own per-frame 3D (``pose_world_landmarks``) for every frame of a video: the peer users already
have. Runs in a separate virtual environment with ``mediapipe==0.10.21`` (its legacy ``mp.solutions.pose``,
the full model bundled in the wheel, tracking mode); ``benchmarks/pose2sim_peer.py`` makes that venv and
calls this. Never imported by bundlebody.

    VENV/bin/python benchmarks/blazepose_world.py VIDEO OUT.npz

Writes ``world (T, 33, 3)`` metres (hip-centred, MediaPipe's axes), ``image (T, 33, 3)`` ``[x px, y px,
visibility]``, ``found (T,)`` bool, ``seconds`` (landmark time, decoding excluded), ``frames``.
"""

from __future__ import annotations

import sys
import time

import cv2
import mediapipe as mp
import numpy as np


def main(video: str, out: str) -> int:
    capture = cv2.VideoCapture(video)
    world, image, found = [], [], []
    spent = 0.0
    with mp.solutions.pose.Pose(static_image_mode=False, model_complexity=1, smooth_landmarks=True) as pose:
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            h, w = frame.shape[:2]
            t0 = time.perf_counter()
            result = pose.process(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
            spent += time.perf_counter() - t0
            if result.pose_world_landmarks is None or result.pose_landmarks is None:
                world.append(np.full((33, 3), np.nan))
                image.append(np.zeros((33, 3)))
                found.append(False)
                continue
            world.append([[p.x, p.y, p.z] for p in result.pose_world_landmarks.landmark])
            image.append([[p.x * w, p.y * h, p.visibility] for p in result.pose_landmarks.landmark])
            found.append(True)
    np.savez(out, world=np.asarray(world, np.float64), image=np.asarray(image, np.float64), found=np.asarray(found, bool),
             seconds=spent, frames=len(found))  # fmt: skip
    print(f"{len(found)} frames, a person in {int(np.sum(found))}, {spent:.1f} s of landmarking ({len(found) / max(spent, 1e-9):.1f} frames/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
