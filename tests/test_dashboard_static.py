"""The dashboard's files on their own: the script parses, and ids the script uses exist."""
from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

STATIC = Path(__file__).resolve().parents[1] / "daemon" / "static"


@pytest.mark.skipif(shutil.which("node") is None, reason="node not installed")
def test_script_parses():
    result = subprocess.run(["node", "--check", str(STATIC / "app.js")], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_every_id_the_script_uses_is_in_the_page():
    js = (STATIC / "app.js").read_text()
    html = (STATIC / "index.html").read_text()
    used = set(re.findall(r'\$\("([\w-]+)"\)', js))
    present = set(re.findall(r'id="([\w-]+)"', html))
    assert used and used <= present, used - present


def test_page_has_no_inline_script_or_style():
    # the Content-Security-Policy (script-src 'self', style-src 'self') would block them
    html = (STATIC / "index.html").read_text()
    assert not re.search(r"<script(?![^>]*\bsrc=)", html)
    assert "<style" not in html and " style=" not in html and " on" + "click=" not in html
