#!/usr/bin/env python3
"""Set-up and entry point for a fresh clone: `python3 dev.py demo` or `python3 dev.py test`.

Creates (or reuses) the virtual environment `.venv`, installs safecoop into it in editable
mode when pyproject.toml changed, builds the generated C library, then runs
  demo → `safecoop reproduce --out results` (the paper's planner scenarios, plots, summary)
  test → the whole pytest suite
Extra arguments are passed on (e.g. `python3 dev.py test -k planner`).
Needs only Python 3.11+ and a C compiler.
"""

import hashlib
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if sys.platform == "win32" else "bin")
STAMP = VENV / ".safecoop-installed"


def run(*cmd):
    result = subprocess.run([str(c) for c in cmd], cwd=ROOT)
    if result.returncode:
        sys.exit(result.returncode)


def ensure_env():
    if sys.version_info < (3, 11):
        sys.exit(f"safecoop needs Python ≥ 3.11, this is {sys.version.split()[0]}")
    if not (BIN / "python").exists():
        print(f"creating {VENV} ...", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    wanted = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if not STAMP.exists() or STAMP.read_text() != wanted:
        print("installing safecoop and its dependencies into .venv ...", flush=True)
        run(BIN / "python", "-m", "pip", "install", "--quiet", "--upgrade", "pip")
        run(BIN / "python", "-m", "pip", "install", "--quiet", "-e", ".[test]")
        STAMP.write_text(wanted)
    run(BIN / "safecoop", "build")


def main():
    if len(sys.argv) < 2 or sys.argv[1] not in ("demo", "test"):
        sys.exit("usage: python3 dev.py demo|test [extra arguments]")
    ensure_env()
    if sys.argv[1] == "demo":
        run(BIN / "safecoop", "reproduce", "--out", "results", "--force", *sys.argv[2:])
    else:
        run(BIN / "python", "-m", "pytest", *sys.argv[2:])


if __name__ == "__main__":
    main()
