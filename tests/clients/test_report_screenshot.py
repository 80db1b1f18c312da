"""``bundlebody report`` in a real browser: headless Chromium renders the report of a folder, offline.

Every request other than the page itself is refused and recorded (there must be none: the plots are
``data:`` PNGs), every image must decode, and the full-page screenshot must not be blank. The screenshot
(and a crop of its top) is kept in the artifacts folder for a person to look at.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from _clients import load_png, screenshot

pytestmark = pytest.mark.clients

PAGE_BACKGROUND = np.array([0xFA, 0xFA, 0xFA])


def test_report_of_a_folder_renders(chromium, demo_fit, tmp_path, artifacts):
    from PIL import Image

    from bundlebody.viz.report import write_report

    folder = tmp_path / "runs"
    for name in ("walk", "walk_again"):
        (folder / name).mkdir(parents=True)
        shutil.copy(demo_fit, folder / name / "fits.npz")
        summary = demo_fit.with_name("summary.json")
        if summary.exists():
            shutil.copy(summary, folder / name / "summary.json")
    result = write_report([folder])
    assert result.path == folder / "report.html" and len(result.fits) == 2
    png = tmp_path / "report.png"
    report = screenshot(chromium, result.path, png, width=1000, height=900, wait="load", full_page=True)
    assert report["requests_blocked"] == [], report["requests_blocked"]
    assert report["page_errors"] == [] and report["console_errors"] == [], report
    images = report["images"]
    assert len(images) == 2 * 4, [i["alt"] for i in images]  # per fit: energies, reprojection, confidence, overlays
    assert all(i["complete"] and i["width"] > 200 and i["height"] > 100 for i in images), images
    shutil.copy(png, artifacts / "report.png")
    img = load_png(png)
    H, W = img.shape[:2]
    assert H > 3000, H  # two long sections
    drawn = float((np.abs(img - PAGE_BACKGROUND) > 24).any(-1).mean())
    with Image.open(png) as full:
        full.crop((0, 0, W, min(H, 1500))).save(artifacts / "report_top.png")
    print(f"report.png: {W}x{H} px, {100 * drawn:.1f}% not background, {len(images)} images ({artifacts / 'report.png'})")
    assert drawn > 0.1, drawn
