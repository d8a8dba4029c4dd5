"""meshio round trips of meshes and point data."""

import numpy as np
import pytest

from vesifem.geometry import ellipsoid_mesh
from vesifem.io import read_mesh, write_mesh


@pytest.mark.parametrize("suffix", [".vtu", ".xdmf"])
@pytest.mark.parametrize("order", [1, 2])
def test_round_trip(tmp_path, suffix, order):
    m = ellipsoid_mesh(2, [1.3, 1.0, 0.6], order=order)
    data = {"force": np.sin(m.points), "tension": m.points[:, 0] ** 2}
    path = write_mesh(tmp_path / f"m{suffix}", m, data)
    m2, pd = read_mesh(path)
    assert np.array_equal(m2.triangles, m.triangles)
    assert np.allclose(m2.points, m.points, rtol=0, atol=1e-15)
    assert set(pd) == set(data)
    for k, v in data.items():
        assert np.allclose(pd[k], v, rtol=0, atol=1e-15)


def test_point_data_shape_checked(tmp_path):
    m = ellipsoid_mesh(1, [1, 1, 1])
    with pytest.raises(ValueError, match="rows"):
        write_mesh(tmp_path / "x.vtu", m, {"bad": np.zeros(3)})


def test_provenance_records_the_commit_of_the_imported_code(monkeypatch):
    """A long-lived process (a sweep's Dask worker) runs the code it imported: the recorded
    commit is the one at import, and a checkout that moved on since is flagged."""
    from vesifem.bem import BemOptions
    from vesifem.dynamics import outputs

    prov = outputs.provenance(BemOptions())
    assert prov["git_commit"] == outputs.IMPORTED_COMMIT
    assert "source_changed_since_import" not in prov or outputs.git_commit() != prov["git_commit"]
    monkeypatch.setattr(outputs, "git_commit", lambda: "0" * 40)
    prov = outputs.provenance(BemOptions())
    assert prov["git_commit"] == outputs.IMPORTED_COMMIT != "0" * 40
    assert prov["source_changed_since_import"] is True
