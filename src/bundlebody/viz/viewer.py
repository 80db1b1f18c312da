"""``bundlebody view``: an interactive 3D viewer of one or more fits, as one self-contained HTML page.

The page (``viewer_assets/viewer.html``) carries everything it needs inline and never touches the network:

* **three.js** (MIT), vendored as ``viewer_assets/three.bundle.min.js`` (three.js with OrbitControls and
  GLTFLoader, built from the npm package by ``viewer_assets/vendor_three.sh``; licence in the file's header
  and in ``three.LICENSE.txt``), inlined as a classic script (a page opened from ``file://`` cannot import
  ES modules);
* for every track (fits file), in its own colour:

  - the **mesh**: the track's GLB export (``bundlebody.export.gltf``, base64), the fitted shape skinned by
    the browser frame by frame from the export's own animation: what you see is exactly the GLB
    ``bundlebody export --format glb`` writes;
  - the **skeleton**: the COCO-17 ``keypoints3d`` plus the recovered root translation, drawn over the mesh;
  - the **camera**: the fitted camera at the world origin looking down -Z with the export's assumed pinhole
    focal length (``export.root_motion``), its frustum drawn out to the track's median root depth, and a
    ray to the current root;

* a timeline (scrubber, play/pause, speed) in seconds: tracks of different frame rates play in step, each
  showing its last frame at or before the playhead (frames are never interpolated). A video track starts
  at its ``first_frame`` (its span: first to last detection) and is hidden outside it; frames of a gap
  (``observed`` False: no detection, the pose bridges it) are drawn dimmed, without joints.

World axes: the glTF world, Y up, metres (``root_motion.CAMERA_TO_WORLD["y"]``). The grid is drawn at the
lowest keypoint of the clip: the fit knows no floor. A track with more than ``max_frames`` frames is
decimated (every N-th frame, as ``export --decimate``), which the page says.

``video``: drawing the source video behind the body is not implemented in the viewer yet (bundlebody does
decode videos: ``bundlebody.video.decode``); the option is accepted and the page and the command say it is
not supported, nothing is faked.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from bundlebody._version import __version__
from bundlebody.errors import BundleBodyError
from bundlebody.io.atomic import atomic_write_text

ASSETS = Path(__file__).resolve().parent / "viewer_assets"
TEMPLATE = "viewer.html"
THREE_BUNDLE = "three.bundle.min.js"
PALETTE = ("#e8743b", "#2f7fc1", "#3a9a4a", "#c03a5b", "#8a5cc2", "#8c6d31", "#d35fb7", "#1aa3a3")
"""Track colours, in order (cycled past eight tracks)."""
BACKGROUND = "#f4f4f2"
MAX_FRAMES = 3000
VIDEO_NOTE = (
    "--video is not supported yet: the viewer does not draw video frames behind the body, so the page shows "
    "the 3D scene only."
)
ALLOWED_URLS = ("http://www.w3.org/1999/xhtml",)
"""The only URL text in a page: an XML namespace name inside three.js (``createElementNS``), never fetched."""


@dataclass
class ViewerResult:
    """What ``write_viewer`` wrote, and what to tell the user."""

    path: Path
    notes: list[str] = field(default_factory=list)
    tracks: list[dict] = field(default_factory=list)


def _asset(name: str) -> str:
    path = ASSETS / name
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BundleBodyError(
            "viewer asset missing: this bundlebody was installed without bundlebody/viz/viewer_assets", where=str(path)
        ) from None


def _b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype="<f4").tobytes()).decode("ascii")


def _label(path: Path) -> str:
    """``walk/fits.npz`` for files named fits.npz (the folder tells them apart), else the file name."""
    return f"{path.parent.name}/{path.name}" if path.name == "fits.npz" and path.parent.name else path.name


def track_data(clip, body, color: str, label: str, notes: Sequence[str] = ()) -> dict:
    """One track of the page: ``clip`` (an ``export.api.Clip``) and its body model (None: no mesh)."""
    from bundlebody.export.gltf import build_gltf, glb_bytes
    from bundlebody.export.root_motion import camera_to_world
    from bundlebody.export.tables import keypoints_world

    keypoints = keypoints_world(clip, "y")  # (T, 17, 3) Y-up world, the glTF's
    root = clip.root_translation @ camera_to_world("y").T
    glb = None
    if body is not None:
        doc, blob = build_gltf(clip, body)
        glb = base64.b64encode(glb_bytes(doc, blob)).decode("ascii")
    e_norm = float(clip.data["E_norm"]) if "E_norm" in clip.data else float("nan")
    first_frame = int(clip.data["first_frame"]) if "first_frame" in clip.data else 0
    observed = np.asarray(clip.data["observed"], bool) if "observed" in clip.data else np.ones(clip.frames, bool)
    W, H = clip.image_size
    return {
        "name": label,
        "source": str(clip.path),
        "color": color,
        "body_model": clip.body_model,
        "frames": clip.frames,
        "fps": clip.fps,
        "fps_assumed": clip.fps_assumed,
        "decimate": clip.decimate,
        "frame_index": [int(first_frame + i) for i in clip.frame_index],
        "times": [round(float(t), 6) for t in clip.times],
        "start": round(first_frame / (clip.fps * clip.decimate), 6),
        "observed": [bool(v) for v in observed],
        "observed_frames": int(np.asarray(observed).sum()),
        "keypoints": _b64(keypoints),
        "root": _b64(root),
        "glb": glb,
        "focal": clip.focal,
        "image_size": [W, H],
        "E_norm": e_norm if math.isfinite(e_norm) else None,
        "notes": list(notes),
    }


def _script_safe(text: str) -> str:
    """JSON text that can sit inside ``<script>``: no ``<`` at all (``\\u003c`` in strings is the same JSON)."""
    return text.replace("<", "\\u003c")


def page_html(tracks: list[dict], notes: Sequence[str], title: str) -> str:
    """The viewer page for ``tracks`` (``track_data`` dicts)."""
    from bundlebody.body.model import COCO17_NAMES
    from bundlebody.viz.plots import COCO17_EDGES

    data = {
        "version": __version__,
        "background": BACKGROUND,
        "keypoint_names": list(COCO17_NAMES),
        "edges": [list(e) for e in COCO17_EDGES],
        "notes": list(notes),
        "tracks": tracks,
    }
    template = _asset(TEMPLATE)
    three = _asset(THREE_BUNDLE)
    if "</script" in three.lower():  # pragma: no cover - checked when vendoring
        raise BundleBodyError("the vendored three.js contains '</script' and cannot be inlined", where=str(ASSETS))
    parts = {
        "__BB_GENERATOR__": html.escape(f"bundlebody {__version__}"),
        "__BB_TITLE__": html.escape(title),
        "__BB_DATA__": _script_safe(json.dumps(data, separators=(",", ":"), allow_nan=False)),
        "__BB_THREE__": three,
    }
    out = template
    for key, value in parts.items():  # THREE last: nothing is substituted inside the inserted texts
        if key not in out:
            raise BundleBodyError(f"viewer template has no {key}", where=str(ASSETS / TEMPLATE))
        out = out.replace(key, value) if key != "__BB_THREE__" else out.replace(key, value, 1)
    return out


def build_tracks(
    fits_paths: Sequence[str | os.PathLike],
    body_for: Callable[[object], object] | None = None,
    *,
    mesh: bool = True,
    decimate: int | None = None,
    focal: float | None = None,
    max_frames: int = MAX_FRAMES,
) -> tuple[list[dict], list[str]]:
    """``track_data`` for every fits file, and the notes for the user.

    ``body_for(clip)`` returns the body model a clip was fitted with (for the mesh); a BundleBodyError from it
    (e.g. an SMPL fit without its model file) leaves that track without a mesh and says why.
    """
    from bundlebody.export.api import load_clip, read_fits

    if not fits_paths:
        raise BundleBodyError("no fits file given", where="FITS")
    if isinstance(max_frames, bool) or int(max_frames) < 1:
        raise BundleBodyError(f"--max-frames must be >= 1, got {max_frames!r}", where="--max-frames")
    tracks: list[dict] = []
    notes: list[str] = []
    labels: list[str] = []
    for index, raw in enumerate(fits_paths):
        path = Path(raw)
        step = decimate
        if step is None:
            frames = int(np.shape(read_fits(path)["pose"])[0])
            step = max(1, math.ceil(frames / int(max_frames)))
        clip = load_clip(path, step, focal)
        track_notes = [n.replace(f"{path}: ", "") for n in clip.notes]
        if step > 1:
            track_notes.append(f"every {step}th frame shown ({clip.frames} frames)")
        body = None
        if mesh:
            if body_for is None:
                track_notes.append("no mesh: no body model given")
            else:
                try:
                    body = body_for(clip)
                except BundleBodyError as error:
                    track_notes.append(f"no mesh: {error}")
        label = _label(path)
        if label in labels:
            label = f"{label} ({index + 1})"
        labels.append(label)
        tracks.append(track_data(clip, body, PALETTE[index % len(PALETTE)], label, track_notes))
        notes.extend(f"{label}: {n}" for n in track_notes)
    return tracks, notes


def default_view_output(fits_paths: Sequence[str | os.PathLike]) -> Path:
    """``<fits stem>.view.html`` next to a single fits file; ``view.html`` in the working folder for several."""
    if len(fits_paths) == 1:
        path = Path(fits_paths[0])
        stem = path.name[:-4] if path.name.endswith(".npz") else path.name
        return path.with_name(stem + ".view.html")
    return Path("view.html")


def write_viewer(
    fits_paths: Sequence[str | os.PathLike],
    out: str | os.PathLike | None = None,
    body_for: Callable[[object], object] | None = None,
    *,
    mesh: bool = True,
    decimate: int | None = None,
    focal: float | None = None,
    max_frames: int = MAX_FRAMES,
    video: str | os.PathLike | None = None,
    title: str | None = None,
) -> ViewerResult:
    """Write the viewer page of ``fits_paths`` to ``out`` (default ``default_view_output``) atomically."""
    fits_paths = [Path(p) for p in fits_paths]
    notes: list[str] = []
    page_notes: list[str] = []
    if video is not None:
        notes.append(VIDEO_NOTE)
        page_notes.append(VIDEO_NOTE)
    tracks, track_notes = build_tracks(
        fits_paths, body_for, mesh=mesh, decimate=decimate, focal=focal, max_frames=max_frames
    )
    notes.extend(track_notes)
    target = Path(out) if out is not None else default_view_output(fits_paths)
    if target.is_dir():
        target = target / default_view_output(fits_paths[:1]).name
    if title is None:
        title = "bundlebody: " + ", ".join(t["name"] for t in tracks)
    text = page_html(tracks, page_notes, title)
    atomic_write_text(target, text)
    return ViewerResult(path=target, notes=notes, tracks=tracks)


def serve(path: str | os.PathLike, host: str = "127.0.0.1", port: int = 0, ready: Callable[[str], None] | None = None):
    """Serve the one page ``path`` over HTTP on ``host:port`` (0: a free port) until interrupted.

    Only that file is served (at ``/`` and at its name); ``ready(url)`` is called once listening.
    """
    from http import HTTPStatus
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    page = Path(path)
    body = page.read_bytes()

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - the http.server API
            if self.path.split("?")[0] not in ("/", "/" + page.name):
                self.send_error(HTTPStatus.NOT_FOUND)
                return
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args) -> None:
            pass

    server = ThreadingHTTPServer((host, int(port)), Handler)
    url = f"http://{host}:{server.server_address[1]}/{page.name}"
    if ready is not None:
        ready(url)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return url
