"""Compose docs/effect.png (the README picture) from the top-view maps `make demo` writes."""
from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
REPORT = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "out" / "report"
PANELS = [("wedge10_h0.6_prusa_rel_top.png", "flat 0.6 mm"), ("wedge10_h0.6.aa_top.png", "anti-aliased 0.6 mm"),
          ("wedge10_h0.2_prusa_rel_top.png", "flat 0.2 mm (3x the layers)")]

fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
for ax, (name, title) in zip(axes, PANELS):
    ax.imshow(mpimg.imread(REPORT / name))
    ax.set_title(title)
    ax.axis("off")
fig.tight_layout()
fig.savefig(ROOT / "docs" / "effect.png", dpi=80)
print(ROOT / "docs" / "effect.png")
