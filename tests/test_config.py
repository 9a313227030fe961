"""config.yaml is the one documented configuration: every key documented, validated by name."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from sublayer.core import config
from sublayer.core.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent


def test_every_key_has_a_comment_with_its_meaning():
    for n, line in enumerate((ROOT / "config.yaml").read_text().splitlines(), 1):
        if re.match(r"^\s+[a-z_]+:\s*\S", line) and not line.strip().startswith("#"):
            assert "#" in line, f"config.yaml:{n}: key without a comment: {line.strip()}"


def test_shipped_defaults_are_the_documented_file():
    import yaml
    assert config.defaults() == yaml.safe_load((ROOT / "config.yaml").read_text())


def test_merge_validates_by_key():
    with pytest.raises(ConfigError, match="nozzle.widht: unknown key"):
        config.merge({"nozzle": {"widht": 0.4}})
    with pytest.raises(ConfigError, match="nozzle.width: must be > 0"):
        config.merge({"nozzle": {"width": 0}})
    with pytest.raises(ConfigError, match="order.enabled: expected true or false"):
        config.merge({"order": {"enabled": "yes"}})
    with pytest.raises(ConfigError, match="unknown section"):
        config.merge({"nozle": {}})
    cfg = config.merge({"nozzle": {"width": 0.4}, "antialias": {"roles": {"exclude": ["skirt"]}}})
    assert cfg["nozzle"]["width"] == 0.4 and cfg["antialias"]["roles"]["exclude"] == ["skirt"]
    assert cfg["nozzle"]["outer_diameter"] == config.defaults()["nozzle"]["outer_diameter"]
    assert config.set_dotted(cfg, "order.time_budget", 50)["order"]["time_budget"] == 50


def test_load_names_the_file_and_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("nozzle:\n  width: [1,\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: line \d+"):
        config.load(bad)
    with pytest.raises(ConfigError, match="missing.yaml"):
        config.load(tmp_path / "missing.yaml")


def test_cli_bad_config_is_one_line_and_exit_2(tmp_path, capsys):
    from sublayer.daemon.cli import main
    bad = tmp_path / "c.yaml"
    bad.write_text("printer:\n  baudrate: fast\n")
    rc = main(["process", "x.gcode", "--mesh", "x.stl", "-o", str(tmp_path / "o.gcode"), "--config", str(bad)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "printer.baudrate: expected a number" in err[0]
    assert not (tmp_path / "o.gcode").exists()
