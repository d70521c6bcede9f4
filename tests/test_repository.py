"""What every clone downloads: no tracked file over 10 MB, a tracked tree under 150 MB, and
a .gitignore that agrees with what is tracked."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_FILE_BYTES = 10 * 1024 * 1024
MAX_TREE_BYTES = 150 * 1024 * 1024


def _git(*args: str) -> list[str]:
    done = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        pytest.skip(f"not a git checkout ({done.stderr.strip()})")
    return [line for line in done.stdout.split("\0" if "-z" in args else "\n") if line]


pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def _tracked() -> dict[str, int]:
    """Tracked path -> size in bytes, for the files of the work tree."""
    sizes = {}
    for path in _git("ls-files", "-z"):
        file = ROOT / path
        if file.is_file():
            sizes[path] = file.stat().st_size
    return sizes


def test_no_tracked_file_is_over_10_mb():
    sizes = _tracked()
    assert sizes, "git ls-files listed nothing"
    large = {path: size for path, size in sizes.items() if size > MAX_FILE_BYTES}
    assert not large, f"tracked files over 10 MB: {large}"


def test_the_tracked_tree_is_under_150_mb():
    total = sum(_tracked().values())
    assert 0 < total < MAX_TREE_BYTES, f"tracked tree: {total / 2**20:.1f} MB"


def test_nothing_tracked_is_ignored():
    ignored = _git("ls-files", "--cached", "--ignored", "--exclude-standard")
    assert not ignored, f"tracked but matched by .gitignore: {ignored[:10]}"
