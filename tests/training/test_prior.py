"""The shipped pose priors (bundlebody.prior.files) and the fitting helpers (bundlebody.training.prior)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bundlebody.body.anny import ANNY_OPTIMISED_BONES
from bundlebody.errors import BundleBodyError
from bundlebody.motion import read_npz
from bundlebody.motion.retarget import retarget
from bundlebody.prior.files import PRIOR_FILES, default_prior_path, load_pose_prior
from bundlebody.training.prior import backwards_knees, knee_flexion_sign, pose_vectors, random_poses

BONES = tuple(ANNY_OPTIMISED_BONES[1:])


@pytest.mark.parametrize("name", sorted(PRIOR_FILES))
def test_shipped_priors_load(name):
    path = default_prior_path(name)
    assert path.stat().st_size < 1_000_000
    assert path.with_suffix(".txt").is_file()
    mix = load_pose_prior(name, bones=BONES)
    assert mix.dim == 3 * (len(ANNY_OPTIMISED_BONES) - 1) == 45
    assert mix.means.shape[0] == 8
    assert "Licence" in mix.provenance and "held out" in mix.provenance.lower()
    if "hdm05" in name:
        assert "CC BY-SA 3.0" in mix.provenance
    else:
        assert "HDM05, SMPL" in mix.provenance  # "No HDM05, SMPL, AMASS or NC data."


def test_bad_prior_path_and_name(tmp_path):
    with pytest.raises(BundleBodyError):
        load_pose_prior(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    with pytest.raises(BundleBodyError):
        load_pose_prior(bad)
    with pytest.raises(BundleBodyError):
        default_prior_path("no_such_prior")
    with pytest.raises(BundleBodyError):
        load_pose_prior("cmu", bones=BONES[:-1])


def test_knee_flexion_axis(anny32):
    # Normal flexion swings the ankle behind the knee; the backwards version must point the other way.
    assert knee_flexion_sign(anny32) in (1.0, -1.0)
    x = torch.zeros(1, 45, dtype=torch.float64)
    d = 3 * (ANNY_OPTIMISED_BONES.index("lowerleg01.L") - 1)
    x[0, d] = 1.0 * knee_flexion_sign(anny32)
    y = backwards_knees(x, anny32)
    assert float(y[0, d] * knee_flexion_sign(anny32)) < -1.0


@pytest.mark.parametrize("name", sorted(PRIOR_FILES))
def test_held_out_frames_score_better(anny32, shared_data, name):
    path = shared_data / "mocap" / "npz" / "cmu_usc_csci520" / "09_06.npz"  # held out: subject 09 (run)
    if not path.is_file():
        pytest.skip("09_06 not in the shared corpus")
    result = retarget(anny32, read_npz(path), fps=30.0, iterations=20)
    x = torch.from_numpy(pose_vectors(result))
    assert len(x) > 20
    mix = load_pose_prior(name)
    real = float(mix.negative_log_likelihood(x).mean())
    rand = float(mix.negative_log_likelihood(random_poses(len(x), mix.dim)).mean())
    back = float(mix.negative_log_likelihood(backwards_knees(x, anny32)).mean())
    assert real < rand - 50.0, (real, rand)
    assert real < back - 20.0, (real, back)
    assert np.isfinite(real)


def test_supported_fit_puts_no_component_on_a_handful_of_frames():
    """Two clusters of 1000 frames and 10 far-out frames, 3 components: k-means++ seeds the far-out frames
    and plain EM keeps a component of weight 0.005 on them (what the rt2 corpus gave: 3 and 16 frames);
    the split move moves that component onto the data."""
    from bundlebody.training.prior import fit_supported_mixture
    from bundlebody.energy.gmm import fit_gaussian_mixture

    g = torch.Generator().manual_seed(0)
    x = torch.cat([
        0.1 * torch.randn(1000, 6, generator=g, dtype=torch.float64) + 1.0,
        0.1 * torch.randn(1000, 6, generator=g, dtype=torch.float64) - 1.0,
        0.05 * torch.randn(10, 6, generator=g, dtype=torch.float64) + 8.0,
    ])  # fmt: skip
    plain = fit_gaussian_mixture(x, components=3, seed=0, regularisation=1e-4)
    assert plain.log_weights.exp().min() < 0.01  # the failure this guards against
    mix = fit_supported_mixture(x, 3, 0, 1e-4, min_weight=0.02, min_frames=50)
    w = mix.log_weights.exp()
    assert w.min() >= 0.02 and (w * len(x)).min() >= 50
    assert float(w.sum()) == pytest.approx(1.0, abs=1e-12)
    one = fit_gaussian_mixture(x, components=1, iterations=1, regularisation=1e-4)
    assert mix.negative_log_likelihood(x).mean() < one.negative_log_likelihood(x).mean() - 1.0
