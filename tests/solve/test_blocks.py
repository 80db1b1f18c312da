"""The arrow (block-tridiagonal + dense shape border) normal equations: solve and damping vs dense algebra."""

from __future__ import annotations

import pytest
import torch

from bundlebody.solve.blocks import ArrowSystem, damped, damping_diagonal, solve_arrow



def _random_dense_arrow(T: int, n: int, S: int, seed: int) -> torch.Tensor:
    """A random SPD ``(T n + S)`` matrix with the arrow pattern: a sum of J^T J of random residual groups,
    each touching one frame (or a neighbouring pair of frames) and the shape, plus a small ridge."""
    g = torch.Generator().manual_seed(seed)
    N = T * n + S
    H = torch.zeros(N, N, dtype=torch.float64)

    def add(columns: list[int], m: int) -> None:
        J = torch.randn(m, len(columns), generator=g, dtype=torch.float64)
        idx = torch.tensor(columns)
        H[idx[:, None], idx[None, :]] += J.T @ J

    shape_cols = list(range(T * n, N))
    for t in range(T):
        add(list(range(t * n, (t + 1) * n)) + shape_cols, n + S + 2)
    for t in range(T - 1):
        add(list(range(t * n, (t + 2) * n)) + shape_cols, n + 1)
    return H + 0.1 * torch.eye(N, dtype=torch.float64)


def _to_arrow(H: torch.Tensor, g: torch.Tensor, T: int, n: int, S: int) -> ArrowSystem:
    blk = lambda a, b: H[a * n : (a + 1) * n, b * n : (b + 1) * n]  # noqa: E731
    D = torch.stack([blk(t, t) for t in range(T)])
    L = torch.stack([blk(t + 1, t) for t in range(T - 1)]) if T > 1 else torch.zeros(0, n, n, dtype=H.dtype)
    C = torch.stack([H[t * n : (t + 1) * n, T * n :] for t in range(T)])
    E = H[T * n :, T * n :]
    return ArrowSystem(D.clone(), L.clone(), C.clone(), E.clone(), g[: T * n].reshape(T, n).clone(), g[T * n :].clone())


@pytest.mark.parametrize("S", [0, 3])
@pytest.mark.parametrize("T", [1, 2, 3, 4, 5, 7, 10, 16, 33])
def test_solve_arrow_matches_dense_solve(T: int, S: int) -> None:
    n = 5
    H = _random_dense_arrow(T, n, S, seed=10 * T + S)
    assert torch.linalg.eigvalsh(H).min() > 0
    g = torch.randn(T * n + S, generator=torch.Generator().manual_seed(99 + T), dtype=torch.float64)
    system = _to_arrow(H, g, T, n, S)

    dense_H, dense_g = system.dense()
    torch.testing.assert_close(dense_H, H, rtol=0, atol=0)
    torch.testing.assert_close(dense_g, g, rtol=0, atol=0)

    dz, db = solve_arrow(system)
    assert dz.shape == (T, n) and db.shape == (S,)
    assert dz.dtype == torch.float64
    expected = torch.linalg.solve(H, -g)
    got = torch.cat([dz.reshape(-1), db])
    assert ((got - expected).norm() / expected.norm()).item() < 1e-10
    # and it really solves H x = -g
    assert ((H @ got + g).norm() / g.norm()).item() < 1e-10


@pytest.mark.parametrize("S", [0, 3])
def test_solve_arrow_ill_conditioned_frames(S: int) -> None:
    """Badly scaled unknowns (pixels next to radians, as the solver's camera and pose) still solve to 1e-10."""
    T, n = 7, 5
    H = _random_dense_arrow(T, n, S, seed=3)
    scale = torch.ones(T * n + S, dtype=torch.float64)
    scale[: T * n].view(T, n)[:, -2:] = 1e-3  # two "pixel" columns per frame
    H = scale[:, None] * H * scale[None, :]
    g = torch.randn(T * n + S, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    dz, db = solve_arrow(_to_arrow(H, g, T, n, S))
    got = torch.cat([dz.reshape(-1), db])
    assert ((H @ got + g).norm() / g.norm()).item() < 1e-10


def test_solve_arrow_raises_when_not_positive_definite() -> None:
    T, n, S = 3, 5, 2
    H = _random_dense_arrow(T, n, S, seed=1)
    H[n : 2 * n, n : 2 * n] -= 1e3 * torch.eye(n, dtype=torch.float64)  # frame 1 indefinite
    system = _to_arrow(H, torch.ones(T * n + S, dtype=torch.float64), T, n, S)
    with pytest.raises(torch.linalg.LinAlgError):
        solve_arrow(system)


def test_solve_arrow_refuses_a_non_finite_system() -> None:
    """A NaN in a block (a diverged linearisation) is an error, never a NaN step."""
    T, n, S = 4, 5, 2
    H = _random_dense_arrow(T, n, S, seed=2)
    system = _to_arrow(H, torch.ones(T * n + S, dtype=torch.float64), T, n, S)
    system.frame_shape[2, 1, 0] = float("nan")
    with pytest.raises(torch.linalg.LinAlgError):
        solve_arrow(system)
    system = _to_arrow(H, torch.ones(T * n + S, dtype=torch.float64), T, n, S)
    system.gradient_frames[3, 0] = float("inf")
    with pytest.raises(torch.linalg.LinAlgError):
        solve_arrow(system)


def test_solve_arrow_leaves_its_system_untouched() -> None:
    """The LAPACK calls work in place on copies: a rejected step reuses the same system."""
    T, n, S = 6, 5, 3
    H = _random_dense_arrow(T, n, S, seed=4)
    system = _to_arrow(H, torch.randn(T * n + S, generator=torch.Generator().manual_seed(1), dtype=torch.float64), T, n, S)
    before = [t.clone() for t in (system.diagonal, system.lower, system.frame_shape, system.shape_shape, system.gradient_frames, system.gradient_shape)]
    first = solve_arrow(system)
    after = (system.diagonal, system.lower, system.frame_shape, system.shape_shape, system.gradient_frames, system.gradient_shape)
    for a, b in zip(before, after):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    second = solve_arrow(system)
    torch.testing.assert_close(first[0], second[0], rtol=0, atol=0)


@pytest.mark.parametrize("S", [0, 3])
def test_damped_adds_expected_diagonal(S: int) -> None:
    T, n = 4, 5
    H = _random_dense_arrow(T, n, S, seed=5)
    # some tiny diagonal entries so the floor matters
    H[2, 2] = 1e-9
    H[2, :2] = H[:2, 2] = H[2, 3:] = H[3:, 2] = 0.0
    if S:
        H[-1, :] = 0.0
        H[:, -1] = 0.0
        H[-1, -1] = 1e-9
    g = torch.randn(T * n + S, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    system = _to_arrow(H, g, T, n, S)
    damping, floor, iso = 0.3, 1e-6, 0.5

    out = damped(system, damping, floor, iso)
    dense_out, g_out = out.dense()

    d = torch.diagonal(system.diagonal, dim1=-2, dim2=-1)  # (T, n)
    frame_scale = torch.clamp(d, min=floor) + iso * d.mean(0)  # mean over frames, per column
    shape_scale = torch.clamp(torch.diagonal(system.shape_shape), min=floor)
    expected = H + torch.diag(damping * torch.cat([frame_scale.reshape(-1), shape_scale]))
    torch.testing.assert_close(dense_out, expected, rtol=1e-15, atol=1e-15)
    torch.testing.assert_close(g_out, g, rtol=0, atol=0)
    # the floor really was hit
    assert frame_scale[0, 2] == pytest.approx(floor + iso * d[:, 2].mean().item(), rel=1e-12)
    if S:
        assert shape_scale[-1] == floor

    d_scale, e_scale = damping_diagonal(system, floor, iso)
    torch.testing.assert_close(d_scale, frame_scale)
    torch.testing.assert_close(e_scale, shape_scale)
    # the scales handed in (as LM does, once per linearisation) are the ones used
    torch.testing.assert_close(damped(system, damping, floor, iso, (d_scale, e_scale)).dense()[0], dense_out, rtol=0, atol=0)
    doubled = damped(system, damping, floor, iso, (2 * d_scale, 2 * e_scale)).dense()[0]
    torch.testing.assert_close(doubled, expected + torch.diag(damping * torch.cat([frame_scale.reshape(-1), shape_scale])),
                               rtol=1e-14, atol=1e-14)  # fmt: skip

    # no isotropic part: plain Marquardt diag(H), floored
    plain = damped(system, damping, floor).dense()[0]
    torch.testing.assert_close(
        plain, H + torch.diag(damping * torch.cat([torch.clamp(d, min=floor).reshape(-1), shape_scale])), rtol=1e-15, atol=1e-15
    )
    # the input system is left as it was
    torch.testing.assert_close(system.dense()[0], H, rtol=0, atol=0)


def test_damped_solve_shrinks_step() -> None:
    """More damping, shorter step (a sanity check of the damped solve LM relies on)."""
    T, n, S = 5, 5, 3
    H = _random_dense_arrow(T, n, S, seed=11)
    g = torch.randn(T * n + S, generator=torch.Generator().manual_seed(12), dtype=torch.float64)
    system = _to_arrow(H, g, T, n, S)
    norms = []
    for mu in (0.0, 1e-2, 1.0, 1e2):
        dz, db = solve_arrow(damped(system, mu, 1e-6, 1.0))
        norms.append(torch.cat([dz.reshape(-1), db]).norm().item())
    assert all(a > b for a, b in zip(norms, norms[1:]))
