"""Shared test helpers: the real data beside the repository (../shared/data), skipped when absent."""
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared_file(*parts: str) -> Path:
    """Path of a file under ../shared/data; skips the test with a reason when it is not there."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{'/'.join(parts)} not present (../shared/data is absent on this machine)")
    return p
