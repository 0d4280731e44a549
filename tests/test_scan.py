"""The scan record's invariants, enforced in one place (validate_scan)."""

import numpy as np
import pytest

from omnipq.data.scan import Scan, ScanError, validate_scan


def _scan(**fields):
    rng = np.random.default_rng(0)
    base = dict(scan_id="s", points=rng.normal(size=(10, 3)).astype(np.float32), source="room.npz")
    base.update(fields)
    return Scan(**base)


def _wall(nx=1.0, ny=0.0, nz=0.0):
    return np.array([[0, 0, 1, nx, ny, nz, 2.0, 2.5]], np.float32)


def test_valid_scan_passes_and_keeps_values():
    scan = _scan(walls=_wall(), colors=np.zeros((10, 3), np.uint8))
    out = validate_scan(scan)
    assert out.points.dtype == np.float32 and out.is_labelled
    np.testing.assert_array_equal(out.points, scan.points)


@pytest.mark.parametrize(
    "fields, problem",
    [
        (dict(points=np.zeros((0, 3), np.float32)), "empty"),
        (dict(points=np.zeros((5, 2), np.float32)), "shape"),
        (dict(points=np.zeros((5, 3), np.int32)), "dtype"),
        (dict(points=np.array([[0, 0, np.nan]], np.float32)), "NaN"),
        (dict(points=np.array([[0, np.inf, 0]], np.float32)), "NaN/inf"),
        (
            dict(points=np.array([[1.0, 2.0, 3.0], [0, 0, 3e30]], np.float32)),
            "1 rows beyond 10000 m",
        ),
        (dict(points=np.array([[5e5, 5.2e6, 30.0]], np.float32)), "local frame"),  # UTM
        (dict(walls=_wall(nx=0.5)), "length"),
        (dict(walls=_wall(nx=0.8, nz=0.6)), "non-horizontal"),
        (dict(colors=np.zeros((3, 3), np.uint8)), "rows"),
    ],
)
def test_bad_scan_names_the_file_and_problem(fields, problem):
    with pytest.raises(ScanError, match=problem) as info:
        validate_scan(_scan(**fields))
    assert "room.npz" in str(info.value)


def test_unit_normal_check_uses_float64():
    # A normal that is unit in float64 but stored as float32 must pass.
    n = np.array([np.cos(0.3), np.sin(0.3), 0.0], np.float32)
    validate_scan(_scan(walls=_wall(nx=float(n[0]), ny=float(n[1]))))
