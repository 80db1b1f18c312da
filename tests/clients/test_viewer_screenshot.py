"""``bundlebody view`` in a real browser: headless Chromium (software WebGL) renders the page, offline.

Every request other than the page itself is refused and recorded (there must be none), the page must
report no error, and the screenshots must show the bodies:

* the default three-quarter view of two tracks (the demo fit and a copy with its camera moved, so the
  second body stands beside the first): enough non-background pixels in the centre, and pixels of both
  track colours;
* the view through the fitted camera (mesh only): the rendered body covers the fit's own 2D torso
  keypoints (``keypoints2d``), i.e. mesh, root motion and camera agree with the fit, and the image
  corners are background.

The screenshots are kept in the artifacts folder (``conftest.artifacts``) for a person to look at.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from _clients import load_png, screenshot

pytestmark = pytest.mark.clients

BACKGROUND = np.array([0xF4, 0xF4, 0xF2])


def _not_background(img: np.ndarray) -> np.ndarray:
    return (np.abs(img - BACKGROUND) > 24).any(-1)


def _orange(img: np.ndarray) -> np.ndarray:  # PALETTE[0] "#e8743b", shaded
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (r - b > 70) & (r > g) & (g > b)


def _blue(img: np.ndarray) -> np.ndarray:  # PALETTE[1] "#2f7fc1", shaded
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (b - r > 60) & (b > g)


@pytest.fixture(scope="module")
def shifted_fit(tmp_path_factory, demo_fit):
    """The demo fit with its camera moved a quarter image to the right: a second track beside the first."""
    with np.load(demo_fit) as z:
        data = {k: z[k] for k in z.files}
    camera = data["camera"].copy()
    camera[:, 1] += 0.25 * float(data["image_size"][0])
    data["camera"] = camera
    path = tmp_path_factory.mktemp("shifted") / "fits.npz"
    np.savez(path, **data)
    return path


def _check_clean(report: dict, tracks: int) -> None:
    assert report["requests_blocked"] == [], report["requests_blocked"]
    assert report["page_errors"] == [] and report["console_errors"] == [], report
    assert report["webgl"], "no WebGL in this Chromium"
    viewer = report["viewer"]
    assert viewer["ready"] and viewer["error"] is None, viewer
    assert [t["mesh"] for t in viewer["tracks"]] == [True] * tracks, viewer


def test_viewer_shows_two_tracks(chromium, demo_fit, shifted_fit, anny32, tmp_path, artifacts):
    from bundlebody.viz.viewer import write_viewer

    page = write_viewer([demo_fit, shifted_fit], tmp_path / "view.html", body_for=lambda clip: anny32).path
    png = tmp_path / "viewer.png"
    report = screenshot(chromium, page, png, width=1200, height=800, wait="viewer", play_ms=1000, frame=60)
    _check_clean(report, 2)
    assert report["viewer"]["frameCount"] == 120 and report["viewer"]["frame"] == 60
    played = report["viewer"]["played"]
    rate = played["frames"] / played["seconds"]
    assert 15 < rate < 45, played  # the play button plays the 30 fps clip at (about) 1x
    shutil.copy(png, artifacts / "viewer.png")
    img = load_png(png)
    H, W = img.shape[:2]
    centre = img[H // 4 : 3 * H // 4, W // 4 : 3 * W // 4]
    covered = float(_not_background(centre).mean())
    orange, blue = int(_orange(img).sum()), int(_blue(img).sum())
    print(f"viewer: played {played['frames']} frames in {played['seconds']:.2f} s; viewer.png: {100 * covered:.1f}% of the centre is not background; {orange} orange, {blue} blue pixels "
          f"({artifacts / 'viewer.png'}; WebGL: {report['webgl']})")  # fmt: skip
    assert covered > 0.08, covered
    assert orange > 3000 and blue > 3000, (orange, blue)


def test_camera_view_lines_up_with_the_fit(chromium, demo_fit, anny32, tmp_path, artifacts):
    from bundlebody.io.fits import read_fits
    from bundlebody.viz.viewer import write_viewer

    data = read_fits(demo_fit)
    Wi, Hi = (float(v) for v in data["image_size"])
    k = 800.0 / max(Wi, Hi)  # the viewport has the image's aspect, so the camera view is the image scaled by k
    page = write_viewer([demo_fit], tmp_path / "camera.html", body_for=lambda clip: anny32).path
    png = tmp_path / "camera_view.png"
    frame = 60
    report = screenshot(chromium, page, png, width=round(Wi * k), height=round(Hi * k), wait="viewer", frame=frame,
                        view="camera", hide=["skeleton", "grid", "camera"], hide_ui=True)  # fmt: skip
    _check_clean(report, 1)
    shutil.copy(png, artifacts / "viewer_camera_view.png")
    img = load_png(png)
    body = _orange(img)
    kp = data["keypoints2d"][frame].astype(np.float64) * k
    points = {
        "left hip": kp[11], "right hip": kp[12],
        "mid shoulders": kp[5:7].mean(0), "torso centre": kp[[5, 6, 11, 12]].mean(0),
    }  # fmt: skip
    for name, (x, y) in points.items():
        patch = body[int(y) - 2 : int(y) + 3, int(x) - 2 : int(x) + 3]
        assert patch.mean() > 0.5, (name, x, y, patch.mean())
    # the body's vertical extent covers the fitted keypoints' (nose to ankles), and nothing is drawn in the corners
    rows = np.flatnonzero(body.any(1))
    assert rows[0] < kp[0, 1] and rows[-1] > kp[15:17, 1].max() - 5, (rows[0], rows[-1], kp[0, 1], kp[15:17, 1])
    for corner in (img[:20, :20], img[:20, -20:], img[-20:, :20], img[-20:, -20:]):
        assert not _not_background(corner).any()
    print(f"camera view: torso keypoints covered by the mesh; body rows {rows[0]}..{rows[-1]} px "
          f"({artifacts / 'viewer_camera_view.png'})")
