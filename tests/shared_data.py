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


def built_once(tmp_path_factory, params, name: str = "tiny.npz") -> Path:
    """A dataset built with models.dataset.build(params) once for the whole run (every xdist
    worker of it: they share the run's temporary root), then copied, with its shards, into a
    fresh folder of the caller's: the modules that train on the same tiny dataset label it once
    (about 15 s of CPU each time), and each may still change its own copy."""
    import fcntl
    import os
    import shutil

    from models.dataset import build
    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    cache = root / f"dataset-{params.key()}"
    cache.mkdir(parents=True, exist_ok=True)
    with open(root / f"dataset-{params.key()}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)            # the first worker builds; the others wait for it
        if not (cache / name).is_file():
            build(params, cache / name, workers=1, progress=False)
    mine = tmp_path_factory.mktemp("ds")
    shutil.copytree(cache, mine, dirs_exist_ok=True)
    return mine / name
