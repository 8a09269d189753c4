"""Where the tests find the repository's golden vectors and the maskrl binary."""

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def vectors_dir() -> Path:
    """`$MASKRL_VECTORS` when set (as for the Rust tests), else the repository's copy."""
    return Path(os.environ.get("MASKRL_VECTORS") or REPO / "vectors")


def maskrl_bin() -> str:
    """`$MASKRL_BIN`, else the workspace's built binary, else `maskrl` on PATH."""
    candidates = [os.environ.get("MASKRL_BIN")]
    candidates += [str(REPO / "target" / p / "maskrl") for p in ("debug", "release")]
    candidates.append(shutil.which("maskrl"))
    for c in candidates:
        if c and Path(c).is_file() and os.access(c, os.X_OK):
            return c
    pytest.fail("no maskrl binary: set MASKRL_BIN or run `cargo build -p cli` first")


@pytest.fixture(scope="session")
def maskrl() -> str:
    return maskrl_bin()
