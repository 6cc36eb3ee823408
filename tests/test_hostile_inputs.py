"""Arguments and files that lie: a negative seed, a simulation of years, a query-only map
whose scales are not numbers, a log named "." — each a one-line error or the right
output, never a traceback or a blank map with exit 0."""

from __future__ import annotations

import os

import numpy as np
import pytest

from slam_hilbert.cli.main import main
from slam_hilbert.pipeline.batch import run_names


@pytest.mark.parametrize("argv, said", [
    (["--seed", "-1"], "a seed is a whole number"),
    (["--duration", "1e9"], "at most 86,400 s"),
    (["--3d", "--lidar", "os1-64", "--duration", "80000"], "GiB of clouds"),
])
def test_simulate_refuses_what_it_cannot_write_in_one_line(tmp_path, capsys, argv, said):
    out = tmp_path / "x.mcap"
    try:
        rc = main(["simulate", "--out", str(out), *argv])
    except SystemExit as stop:  # argparse names the option, exit 2
        rc = stop.code
    err = capsys.readouterr().err.strip()
    assert rc in (1, 2) and said in err and "Traceback" not in err and not out.exists()


def test_a_query_only_map_with_scales_that_are_not_numbers_is_refused(tmp_path, capsys):
    from worlds import disc_world

    from slam_hilbert import HilbertMap
    from slam_hilbert.maps.compact import write_compact_map
    from slam_hilbert.maps.map_file import read_map_file, write_map_file

    hmap = HilbertMap().fit(*disc_world(2000, 0), epochs=1)
    write_compact_map(hmap, tmp_path / "m.hmap")
    data, meta = read_map_file(tmp_path / "m.hmap")
    for key, value in (("scales", np.nan), ("intercept", np.inf)):
        bad = {k: v for k, v in data.items() if k != "meta"}
        m = dict(meta)
        if key == "scales":
            bad["scales"] = np.full_like(data["scales"], value)
        else:
            m["intercept"] = float(value)
        write_map_file(tmp_path / "bad.hmap", bad, m)
        assert main(["render", str(tmp_path / "bad.hmap"), "--out",
                     str(tmp_path / "x.png")]) == 1
        assert "not finite" in capsys.readouterr().err and not (tmp_path / "x.png").exists()


def test_a_log_named_by_its_folder_gets_that_folder_s_name(tmp_path):
    bag = tmp_path / "office_ros2"
    bag.mkdir()
    here = os.getcwd()
    try:
        os.chdir(bag)
        assert run_names([".", "./", str(bag)]) == ["office_ros2", "office_ros2_2",
                                                    "office_ros2_3"]
    finally:
        os.chdir(here)
