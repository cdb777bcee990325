"""Compile `generated/` into a shared library (stdlib only: the runtime may call this).

Flags are strict on purpose: warnings are errors. The library is build output under
`.build/`, never committed; a stamp beside it records the manifest's model hash it was built
from, so a loader can tell a stale library without loading it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from .paths import BUILD_DIR, GENERATED_DIR

CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O3", "-fPIC", "-shared"]


class BuildError(RuntimeError):
    """The C compiler is missing or rejected the generated sources."""


def library_path(build_dir: Path = BUILD_DIR, name: str = "safecoop_planner") -> Path:
    suffix = ".dylib" if sys.platform == "darwin" else ".so"
    return build_dir / f"lib{name}{suffix}"


def compiler() -> str:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise BuildError("no C compiler found: install gcc (or set CC) to build the generated library")
    return cc


def build(generated_dir: Path = GENERATED_DIR, build_dir: Path = BUILD_DIR,
          library: str = "safecoop_planner") -> Path:
    """Compile one library's glue source (named in the manifest); returns the library path."""
    manifest_path = generated_dir / "manifest.json"
    if not manifest_path.exists():
        raise BuildError(f"{manifest_path} is missing: run `safecoop generate` first")
    libraries = json.loads(manifest_path.read_text()).get("libraries", {})
    if library not in libraries:
        raise BuildError(f"{manifest_path} has no library {library!r}: run `safecoop generate`")
    entry = libraries[library]
    source = generated_dir / entry["glue"]["source"]
    target = library_path(build_dir, library)
    build_dir.mkdir(parents=True, exist_ok=True)
    # Compile to a temporary name and rename, so a concurrent loader never sees half a file.
    fd, tmp = tempfile.mkstemp(dir=build_dir, suffix=target.suffix)
    os.close(fd)
    cmd = [compiler(), *CFLAGS, "-I", str(generated_dir), str(source), "-o", tmp, "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        os.unlink(tmp)
        raise BuildError(f"compiling {source} failed ({' '.join(cmd)}):\n{proc.stderr.strip()}")
    os.replace(tmp, target)
    _stamp(target).write_text(entry["model_hash"] + "\n")
    return target


def build_all(generated_dir: Path = GENERATED_DIR, build_dir: Path = BUILD_DIR) -> list[Path]:
    manifest_path = generated_dir / "manifest.json"
    if not manifest_path.exists():
        raise BuildError(f"{manifest_path} is missing: run `safecoop generate` first")
    names = sorted(json.loads(manifest_path.read_text()).get("libraries", {}))
    return [build(generated_dir, build_dir, name) for name in names]


def _stamp(library: Path) -> Path:
    return library.with_name(library.name + ".model-hash")


def built_hash(library: Path) -> str | None:
    """The model hash the library at `library` was built from, or None if it is not built."""
    stamp = _stamp(library)
    if not (library.exists() and stamp.exists()):
        return None
    return stamp.read_text().strip()


def build_source(source: Path, name: str, build_dir: Path = BUILD_DIR) -> Path:
    """Compile one hand-written C source of the runtime (e.g. the A1 link) into `lib<name>.so`,
    unless the library there was built from the same text with the same flags (its stamp)."""
    flags = [*CFLAGS, "-pthread"]
    digest = hashlib.sha256(source.read_bytes() + " ".join(flags).encode()).hexdigest()
    target = library_path(build_dir, name)
    if built_hash(target) == digest:
        return target
    build_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=build_dir, suffix=target.suffix)
    os.close(fd)
    cmd = [compiler(), *flags, str(source), "-o", tmp, "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        os.unlink(tmp)
        raise BuildError(f"compiling {source} failed ({' '.join(cmd)}):\n{proc.stderr.strip()}")
    os.replace(tmp, target)
    _stamp(target).write_text(digest + "\n")
    return target
