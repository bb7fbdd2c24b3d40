"""N-wire middle points (seed 003 eq. 4), the shared-wire trick, and the built-in phantoms."""

import numpy as np
import pytest

from calib.nwire import line_intersection, middle_wire_points, middle_wire_ratio, nwire_triples
from calib.phantom import PhantomDefinition, Wire, WirePattern
from calib.phantoms_builtin import (
    BUILTIN_PHANTOMS,
    builtin_phantom,
    fcal_1_2,
    fcal_2_0,
    seed003_multilayer,
    seed004_five_wire,
)
from calib.sim.ultrasound import GEOMETRIES, simulate_recording


def _true_middle_points(rec):
    """Where each middle wire crosses the image plane, in the phantom frame (from the truth)."""
    m = rec.probe_from_image
    out = []
    for f in range(len(rec.points_px)):
        phantom_from_image = rec.phantom_from_probe[f] @ m
        uv = rec.points_px[f]
        out.append(uv @ phantom_from_image[:3, :2].T + phantom_from_image[:3, 3])
    return np.array(out)                                              # (F, W, 3)


@pytest.mark.parametrize("factory, geometry, n_triples",
                         [(fcal_1_2, "fcal", 3), (fcal_2_0, "fcal", 3),
                          (seed003_multilayer, "seed003", 10)])
def test_similar_triangles_give_the_true_middle_point(factory, geometry, n_triples):
    phantom = factory()
    triples = nwire_triples(phantom)
    assert len(triples) == n_triples
    rec = simulate_recording(phantom, 6, geometry=GEOMETRIES[geometry], render=False, seed=4)
    image, phantom_pts = middle_wire_points(phantom, rec.points_px)
    truth = _true_middle_points(rec)[:, [t.middle for t in triples]]
    assert np.allclose(image, rec.points_px[:, [t.middle for t in triples]])
    assert np.max(np.linalg.norm(phantom_pts - truth, axis=2)) < 1e-9


def test_seed003_shared_wires_give_ten_points_per_image():
    phantom = seed003_multilayer()
    triples = nwire_triples(phantom)
    # layer 1: one N; layers 2-4: wires (1,2,3), (2,3,4), (3,4,5) - inner wires shared
    assert [t.names[1] for t in triples[:4]] == ["L1W2", "L2W2", "L2W3", "L2W4"]
    assert triples[2].names == ("L2W2", "L2W3", "L2W4")
    assert len({t.middle for t in triples}) == 10


def test_eq4_equals_plus_alpha():
    rng = np.random.default_rng(1)
    p1, p3 = rng.normal(size=(50, 2)) * 100, rng.normal(size=(50, 2)) * 100
    t = rng.uniform(0.05, 0.95, 50)
    p2 = p1 + t[:, None] * (p3 - p1)
    alpha = middle_wire_ratio(p1, p2, p3)
    plus = np.linalg.norm(p2 - p1, axis=1) / np.linalg.norm(p3 - p1, axis=1)
    assert np.allclose(alpha, plus) and np.allclose(alpha, t)
    # ratio of lengths along a line is affine-invariant: anisotropic pixels do not matter
    s = np.array([0.078, 0.0736])
    assert np.allclose(middle_wire_ratio(p1 * s, p2 * s, p3 * s), alpha)


def test_missing_wire_gives_nan():
    phantom = fcal_1_2()
    rec = simulate_recording(phantom, 2, render=False, seed=0)
    pts = rec.points_px.copy()
    pts[0, 0] = np.nan
    _, phantom_pts = middle_wire_points(phantom, pts)
    assert np.isnan(phantom_pts[0, 0]).all() and np.isfinite(phantom_pts[0, 1:]).all()
    assert np.isfinite(phantom_pts[1]).all()


def test_line_intersection():
    p = line_intersection([0, 0, 0], [1, 0, 0], [5, -3, 0], [0, 1, 0])
    assert np.allclose(p, [5, 0, 0])
    with pytest.raises(ValueError, match="parallel"):
        line_intersection([0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0])


def _bad_phantom(middle_back=(25, 40, 10), third_front=(45, 0, 10)):
    return PhantomDefinition("bad", (WirePattern("NWire", (
        Wire("a", (20, 0, 10), (20, 40, 10)),
        Wire("b", (40, 0, 10), middle_back),
        Wire("c", third_front, (45, 40, 10)))),))


def test_malformed_nwire_is_named():
    with pytest.raises(ValueError, match=r"N-wire \(a, b, c\): outer wires a and c are not "
                                         r"parallel"):
        nwire_triples(_bad_phantom(third_front=(50, 0, 10)))
    with pytest.raises(ValueError, match="wire b is 2.00 mm off the plane"):
        nwire_triples(_bad_phantom(middle_back=(25, 40, 12)))
    with pytest.raises(ValueError, match="expected shape"):
        middle_wire_points(fcal_1_2(), np.zeros((3, 8, 2)))
    with pytest.raises(ValueError, match="has no N-wire pattern"):
        middle_wire_points(seed004_five_wire(), np.zeros((1, 5, 2)))


def test_builtins():
    assert set(BUILTIN_PHANTOMS) == {"fcal-1.2", "fcal-2.0", "seed003-multilayer",
                                     "seed004-five-wire"}
    assert builtin_phantom("FCAL-1.2") == fcal_1_2()
    with pytest.raises(ValueError, match="not a built-in phantom"):
        builtin_phantom("nope")
    five = seed004_five_wire()
    d = np.array([np.subtract(w.back, w.front) for w in five.wires])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cos = np.abs(d @ d.T)[np.triu_indices(5, 1)]
    assert cos.max() < np.cos(np.radians(5))          # no two wires parallel
    assert len(seed003_multilayer().wires) == 18
    z = sorted({w.front[2] for w in seed003_multilayer().wires})
    assert np.allclose(np.diff(z), 20.0)              # layers 20 mm apart


@pytest.mark.realdata
def test_fcal_1_2_builtin_matches_plus_xml(shared_data):
    from calib.io import read_plus_config

    cfg = read_plus_config(shared_data / "plus-fcal-1.2" /
                           "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml")
    assert cfg.phantom.patterns == fcal_1_2().patterns
    assert cfg.phantom.landmarks == fcal_1_2().landmarks
