"""The overlay draws a track only inside its span, and its gap frames differently from observed ones (issue 14)."""

from __future__ import annotations

import numpy as np
import pytest

from synthetic_people import person

from bundlebody.viz.overlay import draw_skeletons, skeletons_at


def test_nothing_is_drawn_outside_a_tracks_span():
    a = np.zeros((10, 17, 2))
    b = np.ones((4, 17, 2))
    observed = [np.ones(10, bool), np.array([True, False, False, True])]
    skeletons, seen = skeletons_at(3, [a, b], observed, [0, 5])
    assert skeletons[0] is not None and skeletons[1] is None and seen == [True, False]
    skeletons, seen = skeletons_at(6, [a, b], observed, [0, 5])
    assert skeletons[1] is not None and seen == [True, False]  # frame 6 = b's frame 1: a gap
    skeletons, _ = skeletons_at(9, [a, b], observed, [0, 5])
    assert skeletons[1] is None  # past b's last frame (8)


def test_gap_frames_are_drawn_faded_and_dashed():
    frame = np.zeros((480, 640, 3), np.uint8)
    points = person(320, 260)[:, :2]
    solid = draw_skeletons(frame, [points], observed=[True])
    faded = draw_skeletons(frame, [points], observed=[False])
    default = draw_skeletons(frame, [points])
    np.testing.assert_array_equal(solid, default)
    lit_solid, lit_faded = (solid.sum(-1) > 0).sum(), (faded.sum(-1) > 0).sum()
    assert 0 < lit_faded < 0.6 * lit_solid  # thinner, dashed, no joints
    colour = solid[solid.sum(-1) > 0].max(0)
    assert not (faded == colour).all(-1).any()  # never in the observed frames' colour
    assert not draw_skeletons(frame, [None]).any()


def test_the_overlay_is_drawn_at_its_output_size_with_the_skeleton_scaled(tmp_path):
    """``max_side`` scales the frames down (never up) and the fitted points with them; a fast x264 preset."""
    import av

    from synthetic_people import write_video

    from bundlebody.video.decode import iter_frames
    from bundlebody.viz.overlay import render_overlay

    video = write_video(tmp_path / "v.mp4", 6, size=(640, 480))
    points = np.repeat(person(320, 260)[None, :, :2], 6, 0)
    out = tmp_path / "o.mp4"
    render_overlay(video, out, tmp_path / "s.png", [points], [np.ones(6, bool)], fps=10, max_side=320)
    with av.open(str(out)) as container:
        stream = container.streams.video[0]
        assert (stream.codec_context.width, stream.codec_context.height) == (320, 240)
    frame = next(iter(iter_frames(out)))
    x, y = (points[0, 11] + points[0, 12]) / 4  # the hips' midpoint at half size
    patch = frame[int(y) - 3 : int(y) + 4, int(x) - 3 : int(x) + 4].astype(int)
    assert (patch[..., 0] - patch[..., 2]).max() > 60  # the first track's red is there
    render_overlay(video, out, tmp_path / "s.png", [points], [np.ones(6, bool)], fps=10, max_side=4000)
    with av.open(str(out)) as container:
        assert container.streams.video[0].codec_context.width == 640  # never scaled up


def test_every_frame_reaches_the_encoder_thread_in_order_and_its_error_stops_the_overlay(tmp_path, monkeypatch):
    """Frames are encoded on a thread of their own: all of them, in order, flushed at the end; an encoder error
    is raised in the drawing loop and leaves no overlay behind (nor a temporary file)."""
    from synthetic_people import write_video

    from bundlebody.video.decode import iter_frames
    from bundlebody.viz import overlay

    video = write_video(tmp_path / "v.mp4", 12, size=(64, 48))
    out = tmp_path / "o.mp4"
    points = np.repeat(person(32, 26)[None, :, :2] / 10, 12, 0)
    overlay.render_overlay(video, out, tmp_path / "s.png", [points], [np.ones(12, bool)], fps=10)
    assert len(list(iter_frames(out))) == 12

    class Failing:
        def __init__(self, stream):
            self.stream, self.frames = stream, 0

        def encode(self, frame=None):
            self.frames += frame is not None
            if self.frames == 5:
                raise RuntimeError("disk full while encoding")
            return self.stream.encode(frame)

    real = overlay._video_stream
    monkeypatch.setattr(overlay, "_video_stream", lambda *a, **k: Failing(real(*a, **k)))
    broken = tmp_path / "broken.mp4"
    with pytest.raises(RuntimeError, match="disk full while encoding"):
        overlay.render_overlay(video, broken, tmp_path / "s2.png", [points], [np.ones(12, bool)], fps=10)
    assert not broken.exists() and not (tmp_path / "s2.png").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".broken")]
