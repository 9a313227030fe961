"""The systemd unit: `systemd-analyze verify` must be silent (it exits 0 on unknown keys, so
stderr is what counts), and the unit keeps the settings the daemon relies on."""
from __future__ import annotations

import configparser
import os
import shutil
import subprocess

import pytest

UNIT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "systemd", "sublayer.service")
BIN = "/opt/sublayer/.venv/bin/sublayer"

needs_systemd = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                   reason="systemd-analyze not installed (apt-get install systemd)")


def _verify(tmp_path, text: str) -> subprocess.CompletedProcess:
    # verify checks that ExecStart exists; point it at a stand-in executable, change nothing else
    exe = tmp_path / "sublayer"
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(0o755)
    unit = tmp_path / "sublayer.service"
    unit.write_text(text.replace(BIN, str(exe)))
    return subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)


@needs_systemd
def test_unit_verifies_without_warnings(tmp_path):
    with open(UNIT) as f:
        text = f.read()
    assert BIN in text
    r = _verify(tmp_path, text)
    assert r.returncode == 0 and r.stderr == "", r.stderr


@needs_systemd
def test_verify_would_catch_a_bad_key(tmp_path):
    with open(UNIT) as f:
        text = f.read().replace("Type=notify", "Type=notify\nWatchDogSecs=5")
    assert _verify(tmp_path, text).stderr != ""


def test_unit_settings():
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str
    unit.read(UNIT)
    s = unit["Service"]
    assert s["Type"] == "notify" and s["Restart"] == "on-failure" and int(s["WatchdogSec"]) > 0
    assert s["RuntimeDirectory"] == "sublayer" and s["User"] == "sublayer"
    assert "dialout" in s["SupplementaryGroups"].split()
    assert s["ExecStart"] == f"{BIN} serve --config /etc/sublayer/config.yaml"
    # OctoPrint must see the link and the daemon must see the serial port
    assert s.get("PrivateTmp", "no") == "no" and s.get("PrivateDevices", "no") == "no"
    assert "/run/sublayer" in s["ReadWritePaths"].split()
