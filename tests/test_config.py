"""Run configuration: every value checked when the file is read, one line naming the key;
the written config.toml reads back to the same configuration."""

from __future__ import annotations

import time
import tomllib

import pytest

from slam_hilbert.cli.main import main
from slam_hilbert.config import RunConfig, config_from_dict, load_config, to_toml
from slam_hilbert.errors import ConfigError
from slam_hilbert.maps.mapping import make_map

BAD_VALUES = [
    ("graph", "robust", '"nonsense"', "cauchy, huber"),
    ("map", "alpha", "-0.001", "[1e-09, 1]"),
    ("map", "l1_ratio", "5", "[0, 1]"),
    ("keyframes", "distance", "-0.5", "> 0"),
    ("input", "max_odom_gap", "-1.0", "> 0"),
    ("output", "render_resolution", "0", "> 0"),
    ("map", "seed", "-3", ">= 0"),
    ("frontend", "local_window", "0", ">= 1"),
    ("features", "kind", '"wavelet"', "sparse, fourier, nystroem"),
    ("adaptation", "final_map", '"later"', "rebuild, online"),
    ("loop_closure", "min_inliers", "1.5", "[0, 1]"),
    ("input", "odom_time_offset", '"soon"', "auto"),
    ("map", "alpha", '"big"', "expected"),
    ("map", "alpha", "inf", "finite"),
    # settings that used to give a blank map or a MemoryError after scans had run
    ("map", "alpha", "1e300", "[1e-09, 1]"),
    ("features", "gamma", "1e-12", "[0.001, 10000]"),
    ("features", "gamma", "1e12", "[0.001, 10000]"),
    ("features", "radius", "1e-6", "[0.02, 5]"),
    ("features", "tile", "500", "[1, 12]"),
    ("features", "n_components", "200000000", "[1, 100000]"),
    ("sampling", "free_per_metre", "1e7", "[0, 20]"),
    ("input", "max_points", "0", "[1, 2e+07]"),
]


def test_dense_kinds_are_bounded_by_memory_together():
    with pytest.raises(ConfigError, match="n_components = 50000: at most 20,000 for kind "
                                          "nystroem"):
        config_from_dict({"features": {"kind": "nystroem", "n_components": 50000}})
    assert config_from_dict({"features": {"kind": "fourier", "n_components": 50000}})


@pytest.mark.parametrize(("section", "key", "value", "allowed"), BAD_VALUES,
                         ids=[f"{s}.{k}={v}" for s, k, v, _ in BAD_VALUES])
def test_a_bad_value_exits_1_at_once_naming_the_key(tmp_path, capsys, section, key, value,
                                                    allowed):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(f"[{section}]\n{key} = {value}\n")
    t = time.perf_counter()
    rc = main(["demo", "--out", str(tmp_path / "run"), "--config", str(cfg)])
    took = time.perf_counter() - t
    err = capsys.readouterr().err.strip()
    assert rc == 1 and took < 1.0
    assert err.count("\n") == 0, err
    assert f"[{section}] {key}" in err and allowed in err and "bad.toml" in err
    assert not (tmp_path / "run").exists()  # nothing was started


def test_unknown_keys_and_sections_are_named(tmp_path):
    with pytest.raises(ConfigError, match=r"\[frontend\] icp_distance: unknown key"):
        config_from_dict({"frontend": {"icp_distance": 1.0}})
    with pytest.raises(ConfigError, match="unknown key"):
        config_from_dict({"backend": {"x": 1}})


def test_written_config_reads_back_identically():
    cfg = RunConfig()
    cfg.map.t0 = 250.0
    cfg.features.kind = "fourier"
    cfg.features.n_components = 300
    cfg.loop_closure.prior_floor = (0.1, 0.2, 0.03)
    cfg.input.odom_time_offset = -0.13
    again = config_from_dict(tomllib.loads(to_toml(cfg.to_dict())))
    assert again == cfg
    assert config_from_dict(tomllib.loads(to_toml(RunConfig().to_dict()))) == RunConfig()


def test_every_map_parameter_reaches_the_estimator(tmp_path):
    path = tmp_path / "m.toml"
    path.write_text("[map]\nalpha = 0.002\nl1_ratio = 0.3\nschedule = \"global\"\n"
                    "average = false\naverage_start = 5.0\nfit_intercept = true\nt0 = 400.0\n"
                    "calibration_samples = 100\nquery_batch = 512\nseed = 7\n"
                    "[features]\nradius = 0.4\nspacing_ratio = 0.25\n")
    hmap = make_map(load_config(path))
    assert (hmap.alpha, hmap.l1_ratio, hmap.schedule, hmap.average) == (0.002, 0.3,
                                                                        "global", False)
    assert (hmap.average_start, hmap.fit_intercept, hmap.t0) == (5.0, True, 400.0)
    assert (hmap.calibration_samples, hmap.random_state, hmap.query_batch) == (100, 7, 512)
    # and nothing the estimator takes is missing from [map] (features and seed aside)
    from dataclasses import fields

    from slam_hilbert import HilbertMap
    from slam_hilbert.config import MapConfig

    settable = {f.name for f in fields(MapConfig)} | {"features", "random_state"}
    assert set(HilbertMap().get_params(deep=False)) <= settable
    assert hmap.features.radius == 0.4 and hmap.features.spacing == pytest.approx(0.1)


def test_files_of_the_previous_layout_still_read(tmp_path, caplog):
    path = tmp_path / "old.toml"
    path.write_text("[slam]\nloop_radius = 4.0\nrobust = \"huber\"\nlocal_window = 12\n"
                    "front_min_inliers = 0.8\nfinal_map = \"online\"\n"
                    "[map]\nalpha = 0.002\nadapt = \"none\"\nrender_resolution = 0.1\n")
    cfg = load_config(path)
    assert cfg.loop_closure.radius == 4.0 and cfg.graph.robust == "huber"
    assert cfg.frontend.local_window == 12 and cfg.frontend.good_fit_inliers == 0.8
    assert cfg.adaptation.final_map == "online" and cfg.adaptation.mode == "none"
    assert cfg.map.alpha == 0.002 and cfg.output.render_resolution == 0.1
    assert "[slam] loop_radius is now [loop_closure] radius" in caplog.text


def test_configs_built_in_python_are_checked_when_a_run_starts(tmp_path):
    from slam_hilbert.demo import demo_log
    from slam_hilbert.pipeline.run import run_replay

    cfg = RunConfig()
    cfg.frontend.local_window = 0
    with pytest.raises(ConfigError, match=r"\[frontend\] local_window = 0"):
        run_replay(demo_log(), tmp_path / "r", cfg)
