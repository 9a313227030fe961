"""Test-wide settings: tests import their helpers (gcode_gen, peers) from this folder."""
from __future__ import annotations

import os
import sys

from hypothesis import HealthCheck, Phase, settings

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# Shrinking a slow geometric example can take minutes; a failure is reported with its seed anyway.
settings.register_profile("sublayer", deadline=None, suppress_health_check=[HealthCheck.too_slow],
                          phases=[Phase.explicit, Phase.reuse, Phase.generate])
settings.load_profile("sublayer")
