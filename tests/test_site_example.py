"""docs/site.example.toml is a valid site.toml: loaded with navapp's own loader next to a
generated rig.json, its cameras come out as written (no webcam is opened)."""

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from navapp.server.launch import _site_table_field, _site_tables, load_site

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "site.example.toml"


def _rig(names: list[str]) -> dict:
    cams = []
    for i, name in enumerate(names):
        T = np.eye(4)
        T[0, 3] = 0.3 * i
        cams.append(
            {
                "name": name,
                "width": 1920,
                "height": 1080,
                "K": [[1400.0, 0.0, 960.0], [0.0, 1400.0, 540.0], [0.0, 0.0, 1.0]],
                "dist": [0.0, 0.0, 0.0, 0.0, 0.0],
                "T_world_cam": T.tolist(),
            }
        )
    tag = {"size_m": 0.024, "T_body_tag": np.eye(4).tolist()}
    return {
        "tag_family": "tag36h11",
        "cameras": cams,
        "bodies": {"head": {"tags": [{"id": 0, **tag}]}, "coil": {"tags": [{"id": 4, **tag}]}},
    }


@pytest.fixture
def site(tmp_path: Path) -> Path:
    """The example copied beside a rig.json whose cameras are the example's."""
    shutil.copy(EXAMPLE, tmp_path / "site.toml")
    (tmp_path / "rig.json").write_text(json.dumps(_rig(["cam0", "cam1", "cam2"])))
    return tmp_path / "site.toml"


WRITTEN = [
    ("cam0", 0, 1920, 1080, 30.0, "MJPG"),
    ("cam1", 2, 1920, 1080, 30.0, "MJPG"),
    ("cam2", "/dev/video4", 1920, 1080, 30.0, "MJPG"),
]


def test_example_loads_with_its_cameras(site: Path) -> None:
    rig, specs, data = load_site(site)
    assert rig.camera_names == ["cam0", "cam1", "cam2"]
    assert [(s.name, s.device, s.width, s.height, s.fps, s.fourcc) for s in specs] == WRITTEN
    assert _site_table_field(data, "session", "dir", site) == "sessions/current"
    assert _site_table_field(data, "registration", "file", site) is None
    assert _site_tables(data, "devices", site) == []


def test_optional_settings_are_valid_when_uncommented(site: Path) -> None:
    """Lines of '#' followed straight by TOML are the optional settings."""
    text = re.sub(r"(?m)^#(?=[\[\w])", "", site.read_text())
    site.write_text(text)
    _, specs, data = load_site(site)
    assert [(s.name, s.device) for s in specs] == [(w[0], w[1]) for w in WRITTEN]
    assert _site_table_field(data, "registration", "file", site) == "registration.json"
    assert _site_tables(data, "devices", site) == [
        {"name": "tablet", "calibration": "calibrations/tablet.yml"}
    ]
