"""The sorting loop's settings (twin.cell.config.CellConfig): documented, range-checked, read from JSON."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import pytest

from twin.cell.config import CLASS_PICK_CONFIDENCE, CellConfig
from twin.errors import ConfigError

FIELDS = [f.name for f in dataclasses.fields(CellConfig)]


def attribute_docs() -> dict[str, str]:
    """Each field's text in the class docstring's Attributes section."""
    section = CellConfig.__doc__.split("Attributes:", 1)[1]
    docs, name = {}, None
    for line in section.splitlines():
        m = re.match(r"^ {8}(\w+): (.*)", line)
        if m:
            name = m.group(1)
            docs[name] = m.group(2)
        elif name and line.strip():
            docs[name] += " " + line.strip()
    return docs


def test_every_setting_is_documented_with_its_unit():
    docs = attribute_docs()
    assert list(docs) == FIELDS
    for name, text in docs.items():
        assert re.search(r"\[[^\]]+\]|\(0, 1\]", text), f"{name}: no unit or range in {text!r}"


def test_every_setting_is_range_checked():
    for f in dataclasses.fields(CellConfig):
        default = getattr(CellConfig(), f.name)
        bad = {dict: {"valve": -1.0}, tuple: (0.0, -1.0)}.get(type(default), -1)
        with pytest.raises(ConfigError, match=f"cell setting {f.name} = .* out of range: must be"):
            CellConfig(**{f.name: bad})


def test_json_round_trip_and_partial_settings():
    cfg = CellConfig(grip_force=30.0, class_confidence={"valve": 0.8}, shoulder_lift_range=(-3.0, 0.1))
    doc = json.loads(json.dumps(cfg.to_json()))
    assert set(doc) == set(FIELDS)
    assert CellConfig.from_json(doc) == cfg
    assert CellConfig.from_json(CellConfig().to_json()) == CellConfig()
    partial = CellConfig.from_json({"grip_force": 25, "max_picks": 10})
    assert partial.grip_force == 25.0 and isinstance(partial.grip_force, float) and partial.max_picks == 10
    assert partial.class_confidence == CLASS_PICK_CONFIDENCE and partial.speed == 1.0  # the rest: defaults


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ([], "must be a JSON object"),
        ({"grip_forse": 30}, "unknown grip_forse"),
        ({"grip_force": "30"}, 'grip_force must be a finite number, got "30"'),
        ({"grip_force": True}, "grip_force must be a finite number, got true"),
        ({"max_picks": 2.5}, "max_picks must be a whole number, got the number 2.5"),
        ({"max_picks": 0}, "max_picks = 0 is out of range: must be >= 1"),
        ({"speed": 1.5}, r"speed = 1.5 is out of range: must be in \(0, 1\]"),
        ({"class_confidence": {"hammer": 0.7}}, "hammer is not a part class"),
        ({"class_confidence": {"valve": "high"}}, "class_confidence: valve must be a finite number"),
        ({"class_confidence": [0.7]}, "class_confidence must be an object keyed by part class"),
        ({"shoulder_lift_range": [0.0]}, r"shoulder_lift_range \[min, max\] must be a list of 2 finite numbers"),
        ({"shoulder_lift_range": [0.0, -1.0]}, "shoulder_lift_range = .* must be .*min < max"),
    ],
)
def test_bad_settings_are_one_clear_message(doc, message):
    with pytest.raises(ConfigError, match=message):
        CellConfig.from_json(doc)


def test_load_names_the_file(tmp_path: Path):
    path = tmp_path / "cell.json"
    path.write_text(json.dumps({"grip_force": 35.0, "tcp_speed": 0.3}))
    assert CellConfig.load(path) == CellConfig(grip_force=35.0, tcp_speed=0.3)
    path.write_text(json.dumps({"speed": 0}))
    with pytest.raises(ConfigError, match=f"cell settings file {re.escape(str(path))}: cell setting speed"):
        CellConfig.load(path)
    path.write_text("{grip_force: 35}")
    with pytest.raises(ConfigError, match="is not valid JSON"):
        CellConfig.load(path)
    with pytest.raises(ConfigError, match=r"does not exist; write CellConfig\(\).to_json\(\) there"):
        CellConfig.load(tmp_path / "none.json")


def test_run_reads_a_settings_file_and_flags_override_it(tmp_path) -> None:
    from twin.cli import build_parser
    from twin.cli.run import _config

    path = tmp_path / "cell.json"
    path.write_text(json.dumps({"grip_force": 30.0, "max_picks": 10, "retreat_height": 0.12}))
    args = build_parser().parse_args(["run", "--cell-config", str(path), "--max-picks", "5"])
    config = _config(args)
    assert (config.grip_force, config.max_picks, config.retreat_height) == (30.0, 5, 0.12)
    assert _config(build_parser().parse_args(["run"])) == CellConfig()
    path.write_text(json.dumps({"grip_forse": 30.0}))
    with pytest.raises(ConfigError, match="grip_forse"):
        _config(build_parser().parse_args(["run", "--cell-config", str(path)]))


def test_a_switch_takes_true_or_false_only():
    assert CellConfig.from_json({"topple_standing": False}).topple_standing is False
    with pytest.raises(ConfigError, match="topple_standing must be true or false, got the number 1"):
        CellConfig.from_json({"topple_standing": 1})
