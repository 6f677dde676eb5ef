"""Invariances of the allocator features (models.features)."""
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from models.features import internal_coordinates, segment_tokens

coords = st.floats(-100, 100, allow_nan=False, allow_infinity=False)


def _well_conditioned(w):
    """Segments not tiny and bends not near 0 or pi, so angles are not ill-posed."""
    d = np.diff(w, axis=0)
    n = np.linalg.norm(d, axis=1)
    if n.min() < 1e-2 * n.max() or n.min() < 1e-3:
        return False
    u = d / n[:, None]
    cu = np.einsum("ij,ij->i", u[:-1], u[1:])
    return bool(np.all(np.abs(cu) < 0.999))


def _angle_close(a, b, tol=1e-6):
    return np.allclose(np.cos(a), np.cos(b), atol=tol) and np.allclose(np.sin(a), np.sin(b), atol=tol)


@settings(max_examples=60, deadline=None)
@given(arrays(float, st.tuples(st.integers(3, 12), st.just(3)), elements=coords),
       st.integers(0, 2**31 - 1), st.floats(1e-3, 1e3), arrays(float, 3, elements=coords))
def test_features_invariant_to_rotation_translation_scale_3d(w, seed, scale, shift):
    assume(_well_conditioned(w))
    R = Rotation.random(random_state=seed).as_matrix()
    moved = scale * w @ R.T + shift
    l0, k0, t0 = internal_coordinates(w)
    l1, k1, t1 = internal_coordinates(moved)
    assert np.allclose(l0, l1, atol=1e-7) and np.isclose(l0.max(), 1.0)
    assert np.all(l0 > 0) and np.all(l0 <= 1.0)
    assert np.allclose(k0, k1, atol=1e-6)
    assert _angle_close(t0, t1)
    assert np.all((t0 > -np.pi) & (t0 <= np.pi))


@settings(max_examples=60, deadline=None)
@given(arrays(float, st.tuples(st.integers(3, 12), st.just(2)), elements=coords),
       st.integers(0, 2**31 - 1), st.floats(1e-3, 1e3))
def test_planar_curve_in_3d_has_its_2d_features(w2, seed, scale):
    assume(_well_conditioned(w2))
    R = Rotation.random(random_state=seed).as_matrix()
    w3 = scale * np.hstack([w2, np.zeros((len(w2), 1))]) @ R.T + 7.0
    a, b = segment_tokens(w2), segment_tokens(w3)
    assert np.allclose(a[:, :2], b[:, :2], atol=1e-6)
    assert _angle_close(a[:, 2], b[:, 2])
    # planar: torsion only says "same side" (0) or "side switched" (pi)
    assert np.all(np.isclose(np.abs(a[2:, 2]), 0, atol=1e-6) | np.isclose(np.abs(a[2:, 2]), np.pi, atol=1e-6))


def test_2d_turn_signs_become_torsion_flips():
    # left, left, right turns of 90 degrees
    w = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 2.0]])
    length, turn, torsion = internal_coordinates(w)
    assert np.allclose(length, 1.0)
    assert np.allclose(turn, np.pi / 2)
    assert np.allclose(torsion, [0.0, 0.0, np.pi])


def test_helix_has_constant_nonzero_torsion():
    s = np.linspace(0, 4 * np.pi, 25)
    w = np.c_[np.cos(s), np.sin(s), 0.3 * s]
    _, turn, torsion = internal_coordinates(w)
    assert np.allclose(turn, turn[0]) and turn[0] > 0
    assert np.allclose(torsion[1:], torsion[1]) and abs(torsion[1]) > 1e-3
    mirrored = w * np.array([1, 1, -1.0])
    assert np.allclose(internal_coordinates(mirrored)[2][1:], -torsion[1:])


def test_zero_length_segment_is_refused_with_advice():
    with pytest.raises(ValueError, match="merge_repeated"):
        internal_coordinates([[0, 0], [1, 1], [1, 1], [2, 0]])
