"""The pure pieces of the Pose2Sim 4-view check (``bundlebody.experiments.pose2sim_check``): the demo cameras
(``clip_cameras``: VIEWS order, the size rule, refusals), cross-view association (``associate_frame``),
the triangulated ``Reference`` (``triangulate_people``) from synthetic projections of known 3D people through
the real Pose2Sim calibrations, ``match_reference`` and ``evaluate_track`` against hand-built answers.
The whole check (video decoding, BlazePose, a fit) is the slow end-to-end test in tests/eval/test_triangulation.py.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from bundlebody.errors import BundleBodyError
from bundlebody.eval.triangulation import PinholeCamera, projection_matrices
from bundlebody.experiments.pose2sim_check import (
    BODY_JOINTS,
    CLIPS,
    COCO_FLIP,
    VIEWS,
    Reference,
    associate_frame,
    clip_cameras,
    evaluate_track,
    match_reference,
    triangulate_people,
)
from bundlebody.io.keypoints import KeypointSequence


@pytest.fixture(scope="module", params=sorted(CLIPS.values()))
def demo(request, shared_data):
    folder = shared_data / "videos" / "pose2sim" / request.param
    if not (folder / "calibration" / "Calib.qca.txt").exists():
        pytest.skip(f"no Pose2Sim calibration in {folder}")
    return folder


def _body(centre, seed: int) -> np.ndarray:
    """``(17, 3)`` world metres: 17 points of a standing person's extent (0.5 x 0.4 x 1.6 m) about ``centre``."""
    rng = np.random.default_rng(seed)
    points = rng.uniform([-0.25, -0.2, 0.1], [0.25, 0.2, 1.7], (17, 3))
    return points + np.array([centre[0], centre[1], 0.0])


# the demos' subjects stand around (-0.85, 0.05) m; a second person 0.7 m beside them is in every view too
CENTRES = ((-0.85, 0.05), (-0.85, 0.75))


def _seen(cameras: list[PinholeCamera], X: np.ndarray, conf: float = 0.9) -> list[np.ndarray]:
    """Per view ``(17, 3)`` ``[u, v, conf]``: ``X`` through each real camera, lens distortion included."""
    return [np.concatenate([c.project(X), np.full((17, 1), conf)], -1) for c in cameras]


# ----------------------------------------------------------------------------------------------- cameras


def test_clip_cameras_are_the_four_views_in_order_as_calibrated(demo):
    cameras = clip_cameras(demo)
    assert [c.name for c in cameras] == list(VIEWS)
    for c in cameras:
        assert c.size == (1088, 1920)
        np.testing.assert_allclose(c.R @ c.R.T, np.eye(3), atol=1e-6)
    # the same cameras again when the videos are the calibrated size
    same = clip_cameras(demo, [(1088, 1920)] * 4)
    for a, b in zip(cameras, same):
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.t, b.t)


def test_a_slightly_narrower_video_keeps_the_camera_unshifted_with_its_own_size(demo):
    cameras = clip_cameras(demo)
    resized = clip_cameras(demo, [(1080, 1920), (1080, 1920), (1088, 1920), (1088, 1920)])
    assert [c.size for c in resized] == [(1080, 1920), (1080, 1920), (1088, 1920), (1088, 1920)]
    X = np.array([[-0.8, 0.0, 1.0], [-1.0, 0.3, 0.2]])
    for a, b in zip(cameras, resized):
        np.testing.assert_array_equal(a.K, b.K)  # principal point not moved
        np.testing.assert_array_equal(a.projection, b.projection)
        np.testing.assert_array_equal(a.project(X), b.project(X))


@pytest.mark.parametrize("size, text", [((1000, 1920), "video cam02 is 1000x1920, calibrated 1088x1920"),
                                        ((1088, 1900), "video cam02 is 1088x1900, calibrated 1088x1920")])  # fmt: skip
def test_a_video_of_another_size_is_refused_naming_view_and_calibration(demo, size, text):
    with pytest.raises(BundleBodyError, match=text) as info:
        clip_cameras(demo, [(1088, 1920), size, (1088, 1920), (1088, 1920)])
    assert str(demo / "calibration" / "Calib.qca.txt") in str(info.value)


def test_a_calibration_without_one_of_the_views_is_refused(demo, tmp_path):
    folder = tmp_path / "Demo"
    (folder / "calibration").mkdir(parents=True)
    text = (demo / "calibration" / "Calib.qca.txt").read_text()
    (folder / "calibration" / "Calib.qca.txt").write_text(text.replace('serial="cam03"', 'serial="cam99"'))
    with pytest.raises(BundleBodyError, match=r"Calib\.qca\.txt: no camera cam03 \(have cam01, cam02, cam99, cam04\)"):
        clip_cameras(folder)
    shutil.rmtree(folder)


# ------------------------------------------------------------------------------------------- association


def test_two_people_are_grouped_across_views_whatever_their_order(demo):
    cameras = clip_cameras(demo)
    P = projection_matrices(cameras)
    bodies = [_body(c, seed) for seed, c in enumerate(CENTRES)]
    seen = [_seen(cameras, X) for X in bodies]  # [person][view]
    order = [(0, 1), (1, 0), (1, 0), (0, 1)]  # view 1 and 2 list the second person first
    people = [np.stack([seen[p][v] for p in order[v]]) for v in range(4)]
    groups = associate_frame(people, P)
    assert len(groups) == 2
    as_people = sorted([tuple(order[v][i] for v, i in sorted(g.items())) for g in groups])
    assert as_people == [(0, 0, 0, 0), (1, 1, 1, 1)]  # every group is one person in all four views
    for g in groups:
        assert sorted(g) == [0, 1, 2, 3]


def test_a_person_in_one_view_only_is_in_no_group_and_a_left_right_swap_still_joins(demo):
    cameras = clip_cameras(demo)
    P = projection_matrices(cameras)
    a, b = _body(CENTRES[0], 0), _body(CENTRES[1], 1)
    seen_a, seen_b = _seen(cameras, a), _seen(cameras, b)
    swapped = seen_a[2][list(COCO_FLIP)]  # view 2 reports person a with left and right exchanged
    people = [np.stack([seen_a[0], seen_b[0]]), seen_a[1][None], swapped[None], seen_a[3][None]]
    groups = associate_frame(people, P)
    assert groups == [{0: 0, 1: 0, 2: 0, 3: 0}]  # b (view 0 only) is not a group of one
    # a zero threshold links nothing (the 2-view reprojection of float pixels is never exactly 0)
    assert associate_frame(people, P, max_px=0.0) == []


def test_detections_with_too_few_confident_joints_are_not_linked(demo):
    cameras = clip_cameras(demo)
    P = projection_matrices(cameras)
    views = _seen(cameras, _body(CENTRES[0], 0))
    faint = views[1].copy()
    faint[5:, 2] = 0.1  # five confident joints: below the six a pair needs
    groups = associate_frame([views[0][None], faint[None]], P[:2])
    assert groups == []
    assert associate_frame([views[0][None], views[1][None]], P[:2]) == [{0: 0, 1: 0}]


# -------------------------------------------------------------------------------------------- reference


def test_reference_triangulates_known_people_through_the_real_cameras(demo):
    """Two people projected (with the lens distortion) into the four real views, listed in a different order
    per view and frame: the reference holds both at their true positions, every joint from all four views."""
    cameras = clip_cameras(demo)
    T = 3
    truth = np.stack([[_body(np.add(c, [0.05 * t, 0.0]), seed) for seed, c in enumerate(CENTRES)] for t in range(T)])  # (T, 2, 17, 3)
    sequences = []
    for v, camera in enumerate(cameras):
        frames = []
        for t in range(T):
            order = [1, 0] if (t + v) % 2 else [0, 1]
            frames.append([(np.c_[camera.project(truth[t, p]), np.full(17, 0.9)], 0.9) for p in order])
        sequences.append(KeypointSequence.from_frames(frames, image_size=camera.size, fps=60.0))
    reference = triangulate_people(sequences, cameras, max_people=3)
    assert reference.points.shape == (T, 3, 17, 3) and reference.members.shape == (T, 3, 4)
    for t in range(T):
        found = reference.points[t, :2]
        person = [int(np.argmin([np.abs(found[m] - truth[t, p]).max() for p in range(2)])) for m in range(2)]
        assert sorted(person) == [0, 1]
        for m, p in enumerate(person):
            np.testing.assert_allclose(found[m], truth[t, p], atol=2e-3)  # float32 pixels, 4 views
            assert (reference.views[t, m] == 4).all() and (reference.error_px[t, m] < 0.1).all()
            # members: the detection index of person p in each view's listing of frame t
            assert reference.members[t, m].tolist() == [([1, 0] if (t + v) % 2 else [0, 1]).index(p) for v in range(4)]
        assert np.isnan(reference.points[t, 2]).all() and (reference.views[t, 2] == 0).all() and (reference.members[t, 2] == -1).all()


def test_reference_leaves_unconfident_joints_untriangulated(demo):
    cameras = clip_cameras(demo)
    X = _body(CENTRES[0], 3)
    sequences = []
    for v, camera in enumerate(cameras):
        kp = np.c_[camera.project(X), np.full(17, 0.9)]
        if v > 0:
            kp[4, 2] = 0.2  # joint 4 confident in cam01 only: below Pose2Sim's 0.3 elsewhere
        sequences.append(KeypointSequence.from_frames([[(kp, 0.9)]], image_size=camera.size))
    reference = triangulate_people(sequences, cameras, max_people=1)
    assert np.isnan(reference.points[0, 0, 4]).all() and reference.views[0, 0, 4] == 0
    others = [j for j in range(17) if j != 4]
    np.testing.assert_allclose(reference.points[0, 0, others], X[others], atol=2e-3)


# --------------------------------------------------------------------------------------------- matching


def _cam() -> PinholeCamera:
    return PinholeCamera("cam01", (1000, 1000), K=np.array([[1000.0, 0, 500], [0, 1000.0, 500], [0, 0, 1]]), R=np.eye(3),
                         t=np.array([0.0, 0.0, 4.0]))  # fmt: skip


def _two_person_reference(T: int = 4) -> tuple[Reference, np.ndarray]:
    body = np.random.default_rng(0).uniform(-0.4, 0.4, (17, 3))
    points = np.full((T, 3, 17, 3), np.nan)  # slot 2 is padding
    points[:, 0] = body + [0.8, 0.0, 0.0]
    points[:, 1] = body + [-0.8, 0.0, 0.0]
    return Reference(points, np.zeros((T, 3, 17)), np.full((T, 3, 17), 2), np.zeros((T, 3, 4), np.int64)), body


def _observed(camera: PinholeCamera, X: np.ndarray, conf: float = 0.9) -> np.ndarray:
    return np.concatenate([camera.project(X.reshape(-1, 3)).reshape(*X.shape[:-1], 2), np.full((*X.shape[:-1], 1), conf)], -1)


def test_match_picks_the_nearest_person_within_the_threshold():
    camera = _cam()
    reference, _ = _two_person_reference()
    observed = _observed(camera, reference.points[:, 1])  # a track on person 1 ...
    observed[2, :, :2] += 40.0  # ... 40*sqrt(2) = 57 px off in frame 2 (still under 60 px) ...
    observed[3, :, :2] += 50.0  # ... and 71 px off in frame 3
    matched, index = match_reference(reference, camera, observed)
    assert index.tolist() == [1, 1, 1, -1]
    np.testing.assert_array_equal(matched[:3], reference.points[:3, 1])
    assert np.isnan(matched[3]).all()
    _, strict = match_reference(reference, camera, observed, max_px=1.0)
    assert strict.tolist() == [1, 1, -1, -1]


def test_match_needs_four_confident_joints_and_a_reference_frame():
    camera = _cam()
    reference, _ = _two_person_reference(T=4)
    observed = _observed(camera, reference.points[:, 0])
    observed[0, 3:, 2] = 0.2  # three confident joints in frame 0
    observed[1, :, 2] = 0.0  # nobody seen in frame 1
    matched, index = match_reference(reference, camera, observed)
    assert index.tolist() == [-1, -1, 0, 0]
    # a fit starting at clip frame 2 with 4 frames: only its first 2 frames have a reference frame
    late = _observed(camera, np.concatenate([reference.points[2:, 0]] * 2))
    matched, index = match_reference(reference, camera, late, first_frame=2)
    assert index.tolist() == [0, 0, -1, -1] and matched.shape == (4, 17, 3) and np.isnan(matched[2:]).all()


# --------------------------------------------------------------------------------------------- scoring


def _fits(camera: PinholeCamera, world: np.ndarray, init: np.ndarray | None = None) -> dict:
    cam = camera.to_camera(world)
    return {"keypoints3d": cam, "keypoints3d_init": cam if init is None else init, "observed2d": _observed(camera, world)}


def test_a_perfect_track_scores_zero_and_counts_frames_and_joints():
    camera = _cam()
    reference, _ = _two_person_reference(T=5)
    world = reference.points[:, 0]
    fits = _fits(camera, world)
    fits["observed2d"][1, :, 2] = 0.0  # frame 1 unobserved: not evaluated
    truth = world.copy()
    truth[3] = np.nan  # frame 3 unmatched: not evaluated
    out = evaluate_track(fits, truth, camera)
    assert out["frames"] == 3 and out["joints"] == 3 * len(BODY_JOINTS)
    for row in ("init", "ba"):
        assert out[row]["pa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-6)
        assert out[row]["mpjpe_pelvis_mm"] == pytest.approx(0.0, abs=1e-6)
        assert out[row]["proportion_error_pct"] == pytest.approx(0.0, abs=1e-9)
    assert evaluate_track(fits, truth, camera, tuple(range(17)))["joints"] == 3 * 17


def test_a_scaled_body_is_perfect_after_procrustes_but_not_after_the_pelvis():
    """A body 10% too large about its pelvis: PA-MPJPE 0 (alignment with scale) and proportions unchanged,
    pelvis-aligned MPJPE 10% of each joint's distance from the pelvis (computed here by brute force)."""
    camera = _cam()
    reference, _ = _two_person_reference(T=3)
    world = reference.points[:, 1]
    gt = camera.to_camera(world)
    pelvis = 0.5 * (gt[:, 11] + gt[:, 12])[:, None]
    big = pelvis + 1.1 * (gt - pelvis) + np.array([0.3, -0.1, 0.5])  # bigger, and somewhere else
    out = evaluate_track(_fits(camera, world, init=big), world, camera)
    joints = list(BODY_JOINTS)
    expected_mm = 1000 * np.mean(0.1 * np.linalg.norm((gt - pelvis)[:, joints], axis=-1), axis=1).mean()
    assert out["init"]["mpjpe_pelvis_mm"] == pytest.approx(expected_mm, rel=1e-9)
    assert out["init"]["pa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-6)
    assert out["init"]["proportion_error_pct"] == pytest.approx(0.0, abs=1e-9)
    assert out["ba"]["mpjpe_pelvis_mm"] == pytest.approx(0.0, abs=1e-9)


def test_a_longer_forearm_shows_in_the_proportion_error():
    camera = _cam()
    reference, _ = _two_person_reference(T=2)
    world = reference.points[:, 0]
    gt = camera.to_camera(world)
    long_arm = gt.copy()
    long_arm[:, 9] = gt[:, 7] + 1.5 * (gt[:, 9] - gt[:, 7])  # left wrist: the left forearm 50% longer
    out = evaluate_track({"keypoints3d": long_arm, "keypoints3d_init": gt, "observed2d": _observed(camera, world)}, world, camera)
    assert out["init"]["proportion_error_pct"] == pytest.approx(0.0, abs=1e-9)
    assert out["ba"]["proportion_error_pct"] > 1.0 and out["ba"]["pa_mpjpe_mm"] > 1.0
