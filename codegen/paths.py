"""Where the repository keeps generated sources and build output (stdlib only)."""

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
GENERATED_DIR = REPO_ROOT / "generated"
BUILD_DIR = REPO_ROOT / ".build"  # compiled objects: build output, never committed
TEMPLATE_DIR = Path(__file__).resolve().parent / "templates"
