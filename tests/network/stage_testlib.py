"""What the per-instance stages' tests share: two generated mixed bins and the CLI run in-process (a helper
module of a unique name: two folders' ``conftest`` cannot both be imported by name)."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import pytest

from slprnet.cli.main import main

CLASSES = "bunny,candlestick,gear,brick,bracket"


def run_cli(args: list[str]) -> tuple[int, str]:
    """``slprnet ARGS`` in this process: its exit code and stdout."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(args)
    return rc, out.getvalue()


def generate_bins(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two mixed hard-preset bins of 8-10 parts."""
    out = tmp_path_factory.mktemp("bins") / "mixed"
    args = ["data", "generate", "--out", str(out), "--scenes", "2", "--objects", CLASSES, "--mode", "mixed"]
    args += ["--preset", "hard", "--min-objects", "8", "--max-objects", "10", "--seed", "5", "--no-progress"]
    assert main(args) == 0
    return out
