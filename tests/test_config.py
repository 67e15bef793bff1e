from __future__ import annotations

import json
import math

import numpy as np
import pytest

from polarmpc_core import MPCConfig


def test_defaults_are_the_papers():
    c = MPCConfig()
    assert c.N == 4 and c.T == 0.1 and c.v_max == 0.5 and c.w_max == 5.0
    np.testing.assert_array_equal(c.Q, np.diag([1.0, 7.0, 7.0]))
    np.testing.assert_array_equal(c.R, np.diag([0.1, 0.1]))
    assert c.mode == "continuous" and c.input_constraints


def test_full_matrices_and_diagonals_are_equivalent():
    a = MPCConfig(Q=[1, 2, 3], R=[0.5, 0.2])
    b = MPCConfig(Q=np.diag([1, 2, 3]), R=[[0.5, 0], [0, 0.2]])
    assert a == b and hash(a) == hash(b)


def test_round_trip_through_json():
    c = MPCConfig(N=7, Q=[[2, 0.5, 0], [0.5, 3, 0], [0, 0, 1]], R=[1, 2], T=0.05, mode="zoh", schur=True)
    back = MPCConfig.from_dict(json.loads(json.dumps(c.to_dict())))
    assert back == c
    np.testing.assert_array_equal(back.Q, c.Q)
    assert MPCConfig.from_json(c.to_json()) == c


def test_config_is_frozen():
    c = MPCConfig()
    with pytest.raises(AttributeError):
        c.N = 5  # type: ignore[misc]
    with pytest.raises(ValueError):
        c.Q[0, 0] = 3.0


@pytest.mark.parametrize(
    "field, value",
    [
        ("N", 0), ("N", 2.5), ("N", -3), ("N", "4"), ("N", True), ("N", 101),
        ("T", 0.0), ("T", -0.1), ("T", math.nan), ("T", math.inf),
        ("v_max", 0.0), ("v_max", -1.0), ("w_max", 0.0), ("w_max", math.nan),
        ("eps", 0.0), ("eps", -1e-3), ("k_max", 1e-4), ("k_max", math.inf),
        ("rho_rot", -0.1), ("theta_stop", math.nan), ("substeps", 0), ("mode", "foo"),
        ("input_constraints", "yes"), ("k_theta", 0.0),
    ],
)
def test_invalid_scalars_name_the_field_and_range(field, value):
    with pytest.raises(ValueError) as err:
        MPCConfig(**{field: value})
    msg = str(err.value)
    assert field in msg
    if field not in ("mode", "input_constraints", "k_max"):
        assert any(ch in msg for ch in "[(")  # the allowed range is printed


def test_k_max_must_exceed_eps():
    with pytest.raises(ValueError, match="k_max must be greater than eps"):
        MPCConfig(eps=0.5, k_max=0.4)


@pytest.mark.parametrize(
    "Q",
    [
        [1, 2],  # wrong length
        [[1, 0, 0], [0, 1, 0]],  # wrong shape
        [1, -1, 1],  # not PSD
        [[1, 2, 0], [0, 1, 0], [0, 0, 1]],  # not symmetric
        [1, math.nan, 1],
        [1, math.inf, 1],
        "abc",
    ],
)
def test_invalid_Q(Q):
    with pytest.raises(ValueError, match="Q must be a symmetric positive semidefinite"):
        MPCConfig(Q=Q)


def test_Q_may_be_singular_but_R_must_be_definite():
    MPCConfig(Q=[0, 1, 1])
    with pytest.raises(ValueError, match="R must be a symmetric positive definite"):
        MPCConfig(R=[0.1, 0.0])
    with pytest.raises(ValueError, match="R must"):
        MPCConfig(R=[[1, 2], [2, 1]])


def test_default_gains_must_be_stable():
    with pytest.raises(ValueError, match="default_gains"):
        MPCConfig(default_gains=(1.0, 0.5, -1.0))  # k_alpha < k_rho
    with pytest.raises(ValueError, match="default_gains"):
        MPCConfig(default_gains=(1.0, 3.0, 1.0))  # k_beta > 0


def test_from_dict_rejects_unknown_fields_and_non_objects():
    with pytest.raises(ValueError, match="unknown field.*bogus"):
        MPCConfig.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="JSON object"):
        MPCConfig.from_dict([1, 2])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="NaN"):
        MPCConfig.from_json('{"T": NaN}')
    with pytest.raises(ValueError, match="not valid JSON"):
        MPCConfig.from_json('{"T": ')
