"""propsense info: the text report and the one-object JSON contract."""

from __future__ import annotations

import json

import numpy as np

from propsense.cli import main
from propsense.events import EVENT_DTYPE, TRIGGER_DTYPE, SensorSize
from propsense.io import open_writer

KEYS = ["format", "width", "height", "events", "on", "off", "triggers", "t_first_us", "t_last_us"]


def _file(tmp_path, fmt="evt3", ext="raw"):
    ev = np.zeros(1000, EVENT_DTYPE)
    ev["t"] = 5_000 + np.arange(1000) * 100  # 5 ms .. 104.9 ms
    ev["x"] = np.arange(1000) % 320
    ev["y"] = np.arange(1000) % 240
    ev["p"] = (np.arange(1000) % 4 == 0)  # 250 ON
    tr = np.zeros(3, TRIGGER_DTYPE)
    tr["t"] = [10_000, 20_000, 30_000]
    tr["p"] = [1, 0, 1]
    path = tmp_path / f"e.{ext}"
    with open_writer(path, fmt, SensorSize(320, 240)) as w:
        w.write(ev, tr)
    return path


def test_json_is_exactly_one_object_with_the_contract_keys(tmp_path, capsys):
    for fmt, ext in (("evt3", "raw"), ("hdf5", "h5"), ("npz", "npz")):
        path = _file(tmp_path, fmt, ext)
        assert main(["info", str(path), "--json"]) == 0
        out = capsys.readouterr().out
        assert out.count("\n") == 1
        obj = json.loads(out)
        assert list(obj) == KEYS
        assert obj == {"format": fmt, "width": 320, "height": 240, "events": 1000, "on": 250, "off": 750,
                       "triggers": 3, "t_first_us": 5_000, "t_last_us": 104_900}


def test_text_report(tmp_path, capsys):
    assert main(["info", str(_file(tmp_path))]) == 0
    rows = {k.strip(): v.strip() for k, v in (line.rsplit("  ", 1) for line in capsys.readouterr().out.splitlines())}
    assert rows["format"] == "evt3" and rows["sensor"] == "320x240"
    assert (rows["CD events"], rows["ON"], rows["OFF"], rows["triggers"]) == ("1,000", "250", "750", "3")
    assert (rows["first t"], rows["last t"]) == ("5000 us", "104900 us")
    assert rows["duration"] == "0.099900 s"  # (104900 - 5000) µs
    assert rows["mean rate"] == "0.010 Mev/s"  # 1000 events / 0.0999 s


def test_file_without_events(tmp_path, capsys):
    path = tmp_path / "none.raw"
    with open_writer(path, "evt3", SensorSize(8, 8)):
        pass
    assert main(["info", str(path), "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["events"] == 0 and obj["t_first_us"] is None and obj["t_last_us"] is None
