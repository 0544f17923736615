"""The dataset picture: per sequence, each axis's sigma along the drive and the wrong-minimum
fraction, checked against numpy on rows written through the real tables."""

import numpy as np
from test_tables_sql import _cov_row

from neucov import tables
from neucov.generation.dataset_picture import dataset_picture


def test_picture_matches_numpy(tmp_path):
    root = tmp_path / "covariances"
    rng = np.random.default_rng(0)
    sig = {}
    for seq in ("00", "07"):
        rows = []
        for f in range(5):
            s = rng.uniform(0.01, 1.0, 6)
            sig[(seq, f)] = s
            row = _cov_row(f, np.diag(s**2))
            row["frac_off"] = 0.2 * (f % 2)
            rows.append(row)
        tables.write(root, "covariances", tables.to_table("covariances", rows, seq))
    # Rows of another config are left out.
    other = _cov_row(9, np.eye(6), config_hash="other")
    tables.write(root, "covariances", tables.to_table("covariances", [other], "00"))

    pic = dataset_picture(root, tmp_path / "out", "h1")
    assert [p.sequence for p in pic.sequences] == ["00", "07"]
    scale = np.array([100, 100, 100, *(3 * [180 / np.pi])])
    for p in pic.sequences:
        want = np.stack([sig[(p.sequence, f)] for f in range(5)]) * scale
        np.testing.assert_allclose(p.sigma, want, rtol=1e-12)
        assert list(p.frames) == list(range(5))
        np.testing.assert_allclose(p.frac_off, [0, 0.2, 0, 0.2, 0])
    m = pic.metrics()
    assert m["dataset_07_frac_off"] == np.float64(0.08).item()
    assert np.isclose(
        m["dataset_00_median_sigma_x"], np.median([sig[("00", f)][0] for f in range(5)]) * 100
    )
    names = sorted(p.name for p in pic.files)
    assert names == ["dataset.md", "sequence_00.png", "sequence_07.png"]
    assert all(p.stat().st_size > 1000 for p in pic.files if p.suffix == ".png")
    assert "| 07 | 5 |" in pic.markdown and "| 0.080 | 2 |" in pic.markdown
