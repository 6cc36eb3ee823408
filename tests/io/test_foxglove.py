"""Foxglove output: map.mcap validates against the published schemas."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import jsonschema
import numpy as np
from mcap.reader import make_reader


def test_foxglove_map_mcap_validates(tmp_path):
    from slam_hilbert.cli.main import main
    from slam_hilbert.sim.world2d import SimConfig, simulate

    simulate(tmp_path / "s.mcap", SimConfig(seed=4, duration=30.0))
    assert main(["replay", str(tmp_path / "s.mcap"), "--out", str(tmp_path / "d")]) == 0
    schema_file = Path(__file__).parent.parent / "data" / "foxglove_schemas.json"
    schemas = json.loads(schema_file.read_text())
    seen = set()
    with open(tmp_path / "d" / "map.mcap", "rb") as fh:
        for schema, _channel, msg in make_reader(fh).iter_messages():
            body = json.loads(msg.data)
            jsonschema.validate(body, schemas[schema.name])
            seen.add(schema.name)
            if schema.name == "foxglove.Grid":
                cells = np.frombuffer(base64.b64decode(body["data"]), "<f4")
                assert len(cells) % body["column_count"] == 0
                assert ((cells >= 0) & (cells <= 1)).all()
    assert seen == set(schemas) - {"foxglove.PointCloud"}  # 3D maps: test_cloud_logs
