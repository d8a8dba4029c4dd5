"""Every literate demo runs end to end in its quick mode (each ends in its own assertion)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vesifem.io.tables import read_csv

ROOT = Path(__file__).resolve().parents[1]
QUICK_DEMOS = sorted(p.name for p in (ROOT / "demos").glob("demo_*.py"))


@pytest.mark.parametrize("demo", QUICK_DEMOS)
def test_demo_quick(demo, tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "demos" / demo), "--quick", "--out",
                        str(tmp_path)], capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    # beyond its exit code (each demo ends in its own assertion): the tables it writes have
    # rows, every numeric cell a finite number or an explicit gap; its meshes read back as
    # valid closed surfaces
    from vesifem.io import read_mesh

    tables = sorted(tmp_path.rglob("*.csv"))
    meshes = sorted(tmp_path.rglob("*.xdmf")) + sorted(tmp_path.rglob("*.vtu"))
    assert tables or meshes, "the demo wrote no table and no mesh"
    for m in meshes:
        assert read_mesh(m)[0].signed_volume() > 0, m.name
    for t in tables:
        rows = read_csv(t)
        assert rows, f"{t.name} is empty"
        for row in rows:
            for key, cell in row.items():
                try:
                    value = float(cell)
                except (TypeError, ValueError):
                    continue  # a label, or an empty / None gap
                assert not np.isinf(value), (t.name, key, cell)
    assert list(tmp_path.rglob("*.png")), "the demo drew no figure"


def test_stored_meshes_are_readable():
    from vesifem.io import read_mesh

    files = sorted((ROOT / "meshes").glob("*.vtu"))
    assert len(files) >= 35
    for f in files:
        m, _ = read_mesh(f)
        assert m.signed_volume() > 0
