"""Formation shapes, slots and formation error (Fig. 10, spec 5.12, A18)."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uav_formation_env import formation as fm


def _pairwise(off):
    return np.array([np.linalg.norm(a - b) for a, b in itertools.combinations(off, 2)])


def _nearest(off):
    d = np.linalg.norm(off[:, None] - off[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1)


def test_triangle_1800_matches_spec():
    off = fm.slot_offsets("triangle", 3, 1800.0)
    np.testing.assert_allclose(off, [[0, 0, 0], [-1558.85, 900.0, 0], [-1558.85, -900.0, 0]],
                               atol=0.01)


def test_triangle_3600_doubles():
    off = fm.slot_offsets("triangle", 3, 3600.0)
    np.testing.assert_allclose(off, [[0, 0, 0], [-3117.69, 1800.0, 0], [-3117.69, -1800.0, 0]],
                               atol=0.01)
    np.testing.assert_allclose(off, 2.0 * fm.slot_offsets("triangle", 3, 1800.0), atol=1e-9)


@pytest.mark.parametrize("spacing", [1800.0, 3600.0, 500.0])
def test_triangle_is_equilateral(spacing):
    off = fm.slot_offsets("triangle", 3, spacing)
    np.testing.assert_allclose(_pairwise(off), spacing, rtol=1e-12)
    # UAV 2 left-rear, UAV 3 right-rear, 30 deg off the backward axis
    assert off[1, 1] > 0 > off[2, 1]
    assert math.degrees(math.atan2(off[1, 1], -off[1, 0])) == pytest.approx(30.0)


def test_obtuse120():
    off = fm.slot_offsets("obtuse120", 3, 1800.0)
    np.testing.assert_allclose(np.linalg.norm(off[1:], axis=1), 1800.0)
    assert np.linalg.norm(off[1] - off[2]) == pytest.approx(3117.69, abs=0.01)  # 3,118 m apart
    np.testing.assert_allclose(off[1], [-900.0, 1558.85, 0.0], atol=0.01)
    # 120 deg apex angle
    cos_apex = np.dot(off[1], off[2]) / 1800.0**2
    assert math.degrees(math.acos(cos_apex)) == pytest.approx(120.0)


@pytest.mark.parametrize("shape, n", [("v", 3), ("v", 5), ("v", 6), ("line_abreast", 2),
                                      ("line_abreast", 4), ("echelon_left", 4),
                                      ("echelon_right", 3), ("diamond", 4)])
def test_nearest_neighbour_distance_is_spacing(shape, n):
    off = fm.slot_offsets(shape, n, 1800.0)
    assert off.shape == (n, 3)
    np.testing.assert_array_equal(off[0], [0.0, 0.0, 0.0])       # leader at the origin
    np.testing.assert_allclose(_nearest(off), 1800.0, rtol=1e-12)
    # no two slots closer than the spacing
    assert _pairwise(off).min() == pytest.approx(1800.0, rel=1e-12)


def test_v3_equals_triangle():
    np.testing.assert_array_equal(fm.slot_offsets("v", 3, 1800.0),
                                  fm.slot_offsets("triangle", 3, 1800.0))


def test_shape_details():
    la = fm.slot_offsets("line_abreast", 3, 1000.0)
    np.testing.assert_allclose(la, [[0, 0, 0], [0, 1000, 0], [0, -1000, 0]], atol=1e-9)
    el = fm.slot_offsets("echelon_left", 3, 1000.0)
    er = fm.slot_offsets("echelon_right", 3, 1000.0)
    h = 1000.0 * math.sqrt(0.5)
    np.testing.assert_allclose(el, [[0, 0, 0], [-h, h, 0], [-2 * h, 2 * h, 0]], atol=1e-9)
    np.testing.assert_allclose(er[:, 1], -el[:, 1])
    dm = fm.slot_offsets("diamond", 4, 1000.0)
    assert np.linalg.norm(dm[3]) == pytest.approx(2000.0 * math.cos(math.radians(30)))
    assert dm[3, 1] == 0.0 and dm[3, 0] < dm[1, 0]
    np.testing.assert_array_equal(fm.slot_offsets("single", 1, 1800.0), np.zeros((1, 3)))


def test_slot_positions_rotate_with_leader_heading():
    off = fm.slot_offsets("triangle", 3, 1800.0)
    lead = np.array([100.0, 200.0, 50.0])
    s0 = fm.slot_positions(lead, 0.0, off)
    np.testing.assert_allclose(s0, lead + off, atol=1e-9)
    # heading +y (90 deg): behind is -y, left is -x
    s90 = fm.slot_positions(lead, math.pi / 2, off)
    np.testing.assert_allclose(s90[1], lead + [-900.0, -1558.85, 0.0], atol=0.01)
    np.testing.assert_allclose(s90[2], lead + [900.0, -1558.85, 0.0], atol=0.01)
    # heading 180 deg mirrors both axes
    s180 = fm.slot_positions(lead, math.pi, off)
    np.testing.assert_allclose(s180[1], lead + [1558.85, -900.0, 0.0], atol=0.01)
    # the up component is not rotated
    s = fm.slot_positions(np.zeros(3), 1.0, np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 300.0]]))
    np.testing.assert_allclose(s[1], [0.0, 0.0, 300.0], atol=1e-12)


def test_slot_positions_batched():
    off = np.broadcast_to(fm.slot_offsets("triangle", 3, 1800.0), (2, 3, 3))
    lead = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    psi = np.array([0.0, math.pi / 2])
    s = fm.slot_positions(lead, psi, off)
    assert s.shape == (2, 3, 3)
    np.testing.assert_allclose(s[1, 1], [10.0 - 900.0, -1558.85, 0.0], atol=0.01)


def test_slot_positions_are_the_rotation_written_out_bit_for_bit():
    """The compiled slot_positions (slot_point per slot) is p_L + R(psi_L) o in NumPy's operation order,
    bit for bit, and broadcasts like it (one leader for several formations, one heading for several)."""
    rng = np.random.default_rng(3)
    lead, psi, off = rng.normal(0, 5000, (40, 3)), rng.uniform(-7, 7, 40), rng.normal(0, 900, (40, 5, 3))
    c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
    want = lead[:, None] + np.stack([c * off[..., 0] - s * off[..., 1], s * off[..., 0] + c * off[..., 1],
                                     off[..., 2]], -1)
    np.testing.assert_array_equal(fm.slot_positions(lead, psi, off), want)
    one_leader = fm.slot_positions(lead[0], psi[:3], off[0])                     # three headings
    assert one_leader.shape == (3, 5, 3)
    np.testing.assert_array_equal(one_leader, fm.slot_positions(np.repeat(lead[:1], 3, 0), psi[:3],
                                                                np.repeat(off[:1], 3, 0)))
    assert fm.slot_positions(lead[0], psi[0], off[0].astype(np.float32)).dtype == np.float64


def test_slot_positions_refuse_a_position_without_three_components():
    with pytest.raises(ValueError, match=r"slot_positions: leader_pos must have shape \(\.\.\., 3\)"):
        fm.slot_positions(np.zeros(2), 0.0, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="offsets"):
        fm.slot_positions(np.zeros(3), 0.0, np.zeros(3))


def test_formation_slots_are_slot_positions_around_the_first_uav_present():
    """What the observation reads: the leader is the first UAV of the mask (0 if none), the slots are
    slot_positions around it with the offsets from its own, bit for bit."""
    rng = np.random.default_rng(4)
    pos, psi, slots = rng.normal(0, 5000, (30, 4, 3)), rng.uniform(-3, 3, (30, 4)), rng.normal(0, 900, (30, 4, 3))
    mask = rng.random((30, 4)) < 0.5
    mask[0] = False                                                  # nobody present: leader 0
    slot, lead = fm.formation_slots(pos, psi, slots, mask)
    want_lead = np.argmax(mask, axis=1)
    np.testing.assert_array_equal(lead, want_lead)
    rows = np.arange(30)
    np.testing.assert_array_equal(slot, fm.slot_positions(pos[rows, want_lead], psi[rows, want_lead],
                                                          slots - slots[rows, want_lead][:, None]))


@settings(max_examples=50, deadline=None)
@given(st.floats(-10.0, 10.0), st.floats(-1e4, 1e4), st.floats(-1e4, 1e4))
def test_slot_positions_preserve_distances(psi, x, y):
    off = fm.slot_offsets("diamond", 4, 1800.0)
    s = fm.slot_positions(np.array([x, y, 0.0]), psi, off)
    np.testing.assert_allclose(_pairwise(s), _pairwise(off), rtol=1e-9)
    np.testing.assert_allclose(s[0], [x, y, 0.0])


def test_formation_error():
    off = fm.slot_offsets("triangle", 3, 1800.0)
    psi = 0.7
    pos = fm.slot_positions(np.array([500.0, -300.0, 20.0]), psi, off)
    np.testing.assert_allclose(fm.formation_error(pos, psi, off), 0.0, atol=1e-9)
    moved = pos.copy()
    moved[2] += [30.0, -40.0, 0.0]
    np.testing.assert_allclose(fm.formation_error(moved, psi, off), [0.0, 0.0, 50.0], atol=1e-9)
    # the frame follows the leader: a wrong leader heading shows up as wingman error
    err = fm.formation_error(pos, psi + math.pi / 2, off)
    assert err[0] == 0.0 and (err[1:] > 1000.0).all()


@pytest.mark.parametrize("args", [
    ("square", 3, 1800.0),
    ("triangle", 4, 1800.0),
    ("triangle", 2, 1800.0),
    ("diamond", 3, 1800.0),
    ("single", 2, 1800.0),
    ("v", 0, 1800.0),
    ("v", 2.5, 1800.0),
    ("v", 3, 0.0),
    ("v", 3, -100.0),
    ("v", 3, float("nan")),
])
def test_bad_inputs_raise(args):
    with pytest.raises(ValueError):
        fm.slot_offsets(*args)


def test_bad_input_messages():
    with pytest.raises(ValueError, match="shape"):
        fm.slot_offsets("square", 3, 1800.0)
    with pytest.raises(ValueError, match="spacing"):
        fm.slot_offsets("v", 3, -1.0)
    with pytest.raises(ValueError, match="n = 3"):
        fm.slot_offsets("triangle", 4, 1800.0)


def _shape_error_numpy(d, d0, alive):
    """The shape error as NumPy computed it before the compiled pass: its sums in reduce_last's order."""
    from uav_formation_env.geometry import off_diagonal, reduce_last

    n = alive.shape[-1]
    pair = off_diagonal(n) & alive[..., :, None] & alive[..., None, :]
    cnt = reduce_last(np.add, pair)
    total = reduce_last(np.add, np.where(pair, np.abs(d - d0), 0.0))
    return np.where(cnt > 0, total / np.maximum(cnt, 1), 0.0)


@pytest.mark.parametrize("b, n", [(1, 3), (1, 6), (1, 8), (2, 5), (3, 4), (1, 10), (7, 6), (100, 6)])
def test_shape_error_sums_in_numpys_order(b, n):
    """The compiled shape error is NumPy's bit for bit (only +, -, abs and / in the same order; at most 64
    values NumPy sums each row pairwise, which differs from in order at N = 8), alive masks and lone UAVs
    included, and 0 for a UAV with no alive partner."""
    rng = np.random.default_rng(b * 100 + n)
    for _ in range(20):
        pos, off = rng.normal(size=(b, n, 3)) * 300, rng.normal(size=(b, n, 3)) * 100
        alive = rng.random((b, n)) < 0.8
        d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
        d[:, np.arange(n), np.arange(n)] = np.inf
        d0 = np.linalg.norm(off[:, :, None] - off[:, None], axis=-1)
        got = fm.shape_error(pos, off, alive, nominal=d0, distances=d)
        assert got.dtype == np.float64 and got.shape == (b, n)
        assert np.array_equal(got, _shape_error_numpy(d, d0, alive))
        lone = alive.sum(-1, keepdims=True) < 2
        assert (got[(~alive) | lone] == 0).all()


def test_shape_error_of_a_rigid_motion_is_zero_and_broadcasts():
    off = fm.slot_offsets("v", 5, 100.0)
    pos = fm.slot_positions(np.array([10.0, -5.0, 300.0]), 0.7, off)
    assert np.allclose(fm.shape_error(pos, off), 0.0, atol=1e-9)
    pos2 = pos.copy()
    pos2[3] += [0.0, 40.0, 0.0]
    err = fm.shape_error(np.stack([pos, pos2]), off)  # offsets broadcast against the leading axis
    assert err.shape == (2, 5) and np.allclose(err[0], 0.0, atol=1e-9) and err[1, 3] > 10.0
