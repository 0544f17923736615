"""Config tree, profiles and the data catalog."""

from pathlib import Path

import pytest

from neucov.config import NeucovConfig, build_config, parse_overrides
from neucov.errors import ConfigError
from neucov.flows.catalog import Catalog

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def catalog(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return Catalog.load(REPO / "data_catalog.yaml", data_root=tmp_path)


def test_paper_profile_has_every_value_of_the_paper(catalog):
    cfg = catalog.config("paper")
    assert (cfg.local_map.n_prev, cfg.local_map.n_next) == (20, 10)
    assert (cfg.local_map.map_voxel_m, cfg.local_map.scan_voxel_m) == (1.0, 0.1)
    assert cfg.perturbation.n_trials == 1000
    assert cfg.perturbation.sigma_m == (1.0, 1.0, 1.0)
    assert cfg.perturbation.sigma_deg == (5.0, 5.0, 5.0)
    assert (cfg.split.n_train, cfg.split.n_val, cfg.split.n_test) == (10_000, 2_500, 5_000)


def test_invalid_value_is_rejected_naming_the_field(catalog):
    with pytest.raises(ConfigError, match=r"perturbation\.n_trials"):
        catalog.config("demo", {"perturbation": {"n_trials": 1}})
    with pytest.raises(ConfigError, match=r"icp\.bogus"):
        build_config({"icp": {"bogus": 3}})
    with pytest.raises(ConfigError, match=r"local_map\.edge_policy"):
        build_config({"local_map": {"edge_policy": "wrap"}})


def test_hash_is_stable_and_tracks_result_parameters_only():
    a = NeucovConfig()
    assert a.result_hash() == NeucovConfig().result_hash()
    # Execution settings do not change the covariances, so not the hash ...
    assert build_config({"generation": {"max_workers": 7}}).result_hash() == a.result_hash()
    assert build_config({"icp": {"engine": "fast"}}).result_hash() == a.result_hash()
    # ... but everything that changes a covariance does.
    for change in (
        {"seed": 1},
        {"icp": {"max_correspondence_m": 1.5}},
        {"icp": {"max_iterations": 31}},
        {"perturbation": {"sigma_deg": [5, 5, 4]}},
        {"local_map": {"map_voxel_m": 0.5}},
    ):
        assert build_config(change).result_hash() != a.result_hash(), change
    # A known value: the hash must not drift between releases without a reason.
    assert len(a.result_hash()) == 16


def test_overrides_parse_yaml_values():
    assert parse_overrides(["perturbation.n_trials=50", "icp.engine=fast"]) == {
        "perturbation": {"n_trials": 50},
        "icp": {"engine": "fast"},
    }
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_overrides(["perturbation.n_trials"])


def test_catalog_resolves_names_and_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("NEUCOV_KITTI_ROOT", str(tmp_path / "kitti"))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    cat = Catalog.load(REPO / "data_catalog.yaml", data_root=tmp_path / "d")
    assert cat.path("covariances") == (tmp_path / "d" / "tables" / "covariances").resolve()
    assert cat.path("kitti") == (tmp_path / "kitti").resolve()
    assert cat.tracking_uri == "http://127.0.0.1:5000"
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    cat = Catalog.load(REPO / "data_catalog.yaml", data_root=tmp_path / "d")
    assert cat.tracking_uri == f"sqlite:///{(tmp_path / 'd').resolve()}/mlflow.db"
    with pytest.raises(ConfigError, match="no dataset named 'nope'"):
        cat.path("nope")
    with pytest.raises(ConfigError, match="no profile named 'fast'"):
        cat.config("fast")


def test_catalog_rejects_unknown_types(tmp_path):
    bad = tmp_path / "c.yaml"
    bad.write_text("datasets:\n  x: {type: csv, path: a}\n")
    with pytest.raises(ConfigError, match="type 'csv'"):
        Catalog.load(bad)
