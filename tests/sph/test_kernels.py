"""Kernels (eqs. 2.14-2.16): normalisation, symmetry, hand-computed values."""
import math

import numpy as np
import pytest
from scipy.integrate import quad

from flamecli.sph.kernels import poly6, rest_spacing, spiky_grad_scale, support_radius, viscosity_laplacian

H = [0.05, 0.193, 1.0]


@pytest.mark.parametrize("h", H)
def test_poly6_integrates_to_one(h):
    total, _ = quad(lambda r: 4 * math.pi * r * r * poly6(r * r, h), 0.0, h)
    assert total == pytest.approx(1.0, rel=1e-10)


@pytest.mark.parametrize("h", H)
def test_poly6_hand_values(h):
    assert poly6(0.0, h) == pytest.approx(315 / (64 * math.pi * h ** 3), rel=1e-14)
    r = 0.5 * h
    assert poly6(r * r, h) == pytest.approx(315 / (64 * math.pi * h ** 9) * (0.75 * h * h) ** 3, rel=1e-14)
    assert poly6(h * h, h) == 0.0 and poly6(4 * h * h, h) == 0.0


@pytest.mark.parametrize("h", H)
def test_spiky_gradient_hand_values_and_support(h):
    """The printed form of eq. 2.15 (a typo check).  That it is the gradient of the Spiky
    kernel, and that gradients sum to zero over a symmetric neighbourhood, is tested in
    tests/physics/test_equations.py."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        d = rng.uniform(-h, h, 3)
        r = np.linalg.norm(d)
        g = spiky_grad_scale(r, h) * d
        if r < h:
            # eq. 2.15: -45/(pi h^6) (h - r)^2 r_hat, pointing towards the other particle
            expect = -45 / (math.pi * h ** 6) * (h - r) ** 2 * d / r
            assert np.allclose(g, expect, rtol=1e-12)
            assert np.dot(g, d) < 0
        else:
            assert not g.any()
    assert spiky_grad_scale(0.0, h) == 0.0


@pytest.mark.parametrize("h", H)
def test_spiky_gradient_is_derivative_of_spiky_kernel(h):
    # Spiky W = 15/(pi h^6) (h - r)^3: its radial derivative is the scale times r
    W = lambda r: 15 / (math.pi * h ** 6) * (h - r) ** 3
    for r in (0.1 * h, 0.5 * h, 0.9 * h):
        eps = 1e-7 * h
        dW = (W(r + eps) - W(r - eps)) / (2 * eps)
        assert spiky_grad_scale(r, h) * r == pytest.approx(dW, rel=1e-6)


@pytest.mark.parametrize("h", H)
def test_viscosity_laplacian_values(h):
    # the printed form of eq. 2.16 (a typo check); that it is the Laplacian of the viscosity
    # kernel: tests/physics/test_equations.py, against finite differences
    assert viscosity_laplacian(0.0, h) == pytest.approx(45 / (math.pi * h ** 5))
    assert viscosity_laplacian(0.25 * h, h) == pytest.approx(45 / (math.pi * h ** 6) * 0.75 * h)
    assert viscosity_laplacian(h, h) == 0.0


def test_support_radius_gives_n_max_neighbours_at_rest():
    m, rho0, n_max = 0.001, 1.0, 30
    h = support_radius(m, rho0, n_max)
    assert h == pytest.approx(0.19276, rel=1e-4)
    # N_max particles of volume m/rho0 fill the support sphere exactly
    assert n_max * m / rho0 == pytest.approx(4 / 3 * math.pi * h ** 3)
    assert rest_spacing(m, rho0) == pytest.approx(0.1)
