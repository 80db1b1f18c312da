"""``bundlebody.viz.plots``: the COCO-17 skeleton edges and the three-panel demo figure.

The edges are checked as a graph (every keypoint drawn, no repeats, left/right mirror symmetric). The demo
figure is decoded back from the PNG it writes: its pixel size is the figure's (15 x 4.8 in at 110 dpi),
it is written atomically (an old file replaced, nothing left beside it), and what it draws depends on the
arrays it is given.
"""

from __future__ import annotations

import numpy as np
import pytest

from bundlebody.errors import BundleBodyError
from bundlebody.viz.plots import COCO17_EDGES, demo_figure

# COCO-17: nose, eyes, ears, shoulders, elbows, wrists, hips, knees, ankles (left before right)
MIRROR = [0, 2, 1, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15]


def test_coco17_edges_cover_every_keypoint_once_each_and_are_mirror_symmetric():
    edges = {tuple(sorted(e)) for e in COCO17_EDGES}
    assert len(edges) == len(COCO17_EDGES) == 16  # no edge twice, in either direction
    assert all(a != b for a, b in edges)
    assert {k for e in edges for k in e} == set(range(17))
    mirrored = {tuple(sorted((MIRROR[a], MIRROR[b]))) for a, b in edges}
    assert mirrored == edges
    # the limbs chain shoulder -> elbow -> wrist and hip -> knee -> ankle on both sides
    for chain in ((5, 7, 9), (6, 8, 10), (11, 13, 15), (12, 14, 16)):
        assert {tuple(sorted(chain[:2])), tuple(sorted(chain[1:]))} <= edges


def _inputs(T: int = 6, seed: int = 0, offset_px: float = 0.0):
    rng = np.random.default_rng(seed)
    size = (640.0, 480.0)
    fitted = rng.uniform(100.0, 400.0, (T, 17, 2)) + offset_px
    observed = np.concatenate([fitted + rng.normal(0.0, 3.0, fitted.shape), np.ones((T, 17, 1))], -1)
    observed[:, ::4, 2] = 0.0  # some keypoints unseen
    truth = rng.normal(0.0, 0.3, (T, 17, 3)) + [0.0, 0.0, 4.0]
    init = truth + rng.normal(0.0, 0.05, truth.shape)
    fit = truth + rng.normal(0.0, 0.02, truth.shape)
    err_init = rng.uniform(40.0, 60.0, T)
    err_fit = rng.uniform(10.0, 20.0, T)
    err_fit[2] = np.nan  # a frame without a score
    return dict(observed_2d=observed, fitted_2d=fitted, truth_3d=truth, init_3d=init, fit_3d=fit,
                error_init_mm=err_init, error_fit_mm=err_fit, frame=3, image_size=size)  # fmt: skip


def _read_png(path):
    from PIL import Image

    with Image.open(path) as image:
        assert image.format == "PNG"
        return np.asarray(image.convert("RGB"))


def test_demo_figure_writes_a_png_of_the_stated_size(tmp_path):
    out = tmp_path / "demo.png"
    assert demo_figure(out, **_inputs()) == out
    pixels = _read_png(out)
    assert pixels.shape == (round(4.8 * 110), 15 * 110, 3)  # 528 x 1650
    # the fit is drawn in tab:red (214, 39, 40): some pixels must be close to it
    red = np.abs(pixels.astype(int) - [214, 39, 40]).sum(-1) < 30
    assert red.sum() > 500
    assert (pixels.reshape(-1, 3) == 255).all(-1).mean() > 0.5  # mostly white background


def test_demo_figure_replaces_an_old_file_atomically(tmp_path):
    out = tmp_path / "demo.png"
    out.write_bytes(b"old picture")
    demo_figure(str(out), **_inputs())  # a str path works too
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo.png"]


def test_demo_figure_draws_what_it_is_given(tmp_path):
    a, b, c = tmp_path / "a.png", tmp_path / "b.png", tmp_path / "c.png"
    demo_figure(a, **_inputs(seed=1))
    demo_figure(b, **_inputs(seed=1))
    demo_figure(c, **_inputs(seed=1, offset_px=120.0))
    pa, pb, pc = _read_png(a), _read_png(b), _read_png(c)
    np.testing.assert_array_equal(pa, pb)  # deterministic
    third = pa.shape[1] // 3
    # moving the fitted 2D skeleton changes the image panel (left third) only
    assert (pa[:, :third] != pc[:, :third]).any()
    np.testing.assert_array_equal(pa[:, third + 40 :], pc[:, third + 40 :])


def test_demo_figure_of_a_frame_outside_the_clip_fails_and_writes_nothing(tmp_path):
    with pytest.raises((IndexError, BundleBodyError)):
        demo_figure(tmp_path / "x.png", **{**_inputs(T=4), "frame": 4})
    assert not list(tmp_path.iterdir())
