"""The floor textures in physical terms (textures.describe), as a Markdown table:

    python benchmarks/texture_table.py

For each built-in kind at the schema's defaults (a 1 m tile, the noise floor's 0.1 m base
wavelength, 0.125 m checker squares) and at the contrasts scenarios/texture_contrast.toml
flies: the RMS contrast (grey std over mean) and the correlation length in metres."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from harness.world import textures  # noqa: E402

CONTRASTS = (0.05, 0.1, 0.2, 0.4, 1.0)
print("| texture | feature m | " + " | ".join(f"RMS contrast at {c:g}" for c in CONTRASTS) + " |")
print("|---|---|" + "---|" * len(CONTRASTS))
for kind in textures.KINDS:
    ds = [textures.describe(textures.make(kind, 1.0, contrast=c), 1.0) for c in CONTRASTS]
    print(f"| {kind} | {ds[-1]['feature_m']:.4f} | " + " | ".join(f"{d['rms_contrast']:.3f}" for d in ds) + " |")
