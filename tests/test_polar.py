"""The polar error model: conventions, cases A/B, and eq. (9)-(12) by finite differences."""
from __future__ import annotations

import math

import numpy as np
import pytest

from polarmpc_core import polar_error, unicycle, wrap_angle
from polarmpc_core.polar import polar_error_paper


def _rand_pose(rng):
    return (rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-math.pi, math.pi))


def test_target_minus_robot_convention():
    # Robot at the origin facing +x, target straight ahead: forward case, alpha = 0.
    e = polar_error((0, 0, 0), (1, 0, 0))
    assert e.case == 1 and e.rho == pytest.approx(1) and e.alpha == pytest.approx(0) and e.beta == pytest.approx(0)
    # Target straight behind: backward case, alpha = 0 measured from the rear.
    e = polar_error((0, 0, 0), (-1, 0, 0))
    assert e.case == -1 and e.alpha == pytest.approx(0) and e.beta == pytest.approx(0)
    # Target to the left: alpha = +pi/2 belongs to case A (the boundary is A's).
    e = polar_error((0, 0, 0), (0, 1, 0))
    assert e.case == 1 and e.alpha == pytest.approx(math.pi / 2)


def test_angles_wrapped_and_case_rule():
    rng = np.random.default_rng(1)
    for _ in range(500):
        e = polar_error(_rand_pose(rng), _rand_pose(rng))
        for a in (e.alpha, e.beta, e.theta_p):
            assert -math.pi < a <= math.pi
        assert e.rho >= 0
        assert (abs(e.alpha) <= math.pi / 2 + 1e-12)
        assert e.beta == pytest.approx(wrap_angle(-e.theta_p - e.alpha), abs=1e-12)


def test_wrap_angle_range():
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


@pytest.mark.parametrize("case", [1, -1])
def test_error_dynamics_match_eq_12(case):
    """d/dt (rho, alpha, beta) equals (12) with v replaced by s*v, in both cases."""
    rng = np.random.default_rng(7 if case == 1 else 8)
    checked = 0
    while checked < 200:
        pose, target = np.array(_rand_pose(rng)), np.array(_rand_pose(rng))
        e = polar_error(pose, target)
        if e.case != case or e.rho < 0.2 or abs(abs(e.alpha) - math.pi / 2) < 0.05 or abs(abs(e.beta)) > 3.0:
            continue
        v, w = rng.uniform(-1, 1), rng.uniform(-2, 2)
        h = 1e-6
        f = np.array(unicycle(tuple(pose), v, w))
        ep = polar_error(pose + h * f, target, case=case)
        em = polar_error(pose - h * f, target, case=case)
        d = lambda a, b: wrap_angle(a - b) / (2 * h)  # noqa: E731
        sv = case * v
        rho_dot = -sv * math.cos(e.alpha)
        alpha_dot = sv * math.sin(e.alpha) / e.rho - w
        beta_dot = -sv * math.sin(e.alpha) / e.rho
        assert (ep.rho - em.rho) / (2 * h) == pytest.approx(rho_dot, abs=1e-5)
        assert d(ep.alpha, em.alpha) == pytest.approx(alpha_dot, abs=1e-5)
        assert d(ep.beta, em.beta) == pytest.approx(beta_dot, abs=1e-5)
        checked += 1


def test_paper_literal_convention_is_mirrored():
    """The paper's robot-minus-target error points the bearing the wrong way."""
    lit = polar_error_paper((0, 0, 0), (1, 0, 0))
    assert lit.case == -1  # the target ahead looks like it is behind
    rng = np.random.default_rng(3)
    for _ in range(100):
        pose, target = _rand_pose(rng), _rand_pose(rng)
        a, b = polar_error(pose, target), polar_error_paper(pose, target)
        assert a.rho == pytest.approx(b.rho)
        assert a.case == -b.case or abs(abs(a.alpha) - math.pi / 2) < 1e-9


def test_hysteresis_keeps_previous_case():
    pose, target = (0, 0, 0), (math.cos(1.7), math.sin(1.7), 0)  # |alpha_A| = 1.7 > pi/2
    assert polar_error(pose, target).case == -1
    assert polar_error(pose, target, prev_case=1, hysteresis=0.2).case == 1
    assert polar_error(pose, target, prev_case=1, hysteresis=0.1).case == -1


def test_bad_case_argument():
    with pytest.raises(ValueError, match="case"):
        polar_error((0, 0, 0), (1, 0, 0), case=2)
