"""The repository's fixed places, in one module (imported by every layer; imports nothing of ours)."""
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent          # the repository (an editable install's checkout)
SCENARIO_DIR = ROOT / "scenarios"                        # shipped scenario files and gains
CACHE_DIR = ROOT / ".cache"                              # jax/ (compiled programs), textures/ (mip atlases)
LOCK = ROOT / "requirements.lock"                        # the pinned dependencies (provenance hashes it)
MJCF_PATH = Path(__file__).resolve().parent / "world" / "assets" / "quadrotor.xml"   # the airframe
