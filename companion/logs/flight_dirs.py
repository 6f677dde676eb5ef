"""The service's log directory: one new folder per flight, the oldest removed past a size limit.

Folders are named by the UTC time the flight's session started (20261217-193012, then -2, -3
for a second one in the same second), so their names sort in time order and a pilot finds a
flight by when it was. Only folders with that name pattern are ever removed: anything else a
user keeps in the directory stays.
"""
from __future__ import annotations

import re
import shutil
import time
from pathlib import Path

NAME = re.compile(r"^\d{8}-\d{6}(-\d+)?$")


def new_flight_dir(root: str | Path, now: float | None = None) -> Path:
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(time.time() if now is None else now))
    for n in range(1, 1000):
        p = root / (stamp if n == 1 else f"{stamp}-{n}")
        try:
            p.mkdir()
            return p
        except FileExistsError:
            continue
    raise OSError(f"cannot create a new flight folder in {root}")


def _size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def _order(p: Path) -> tuple[str, int]:
    stamp, _, n = p.name.partition("-")[2].partition("-")
    return p.name[:15], int(n or 1)


def flight_dirs(root: str | Path) -> list[Path]:
    """The flight folders in `root`, oldest first."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted((p for p in root.iterdir() if p.is_dir() and NAME.match(p.name)), key=_order)


def prune(root: str | Path, max_bytes: int, keep: Path | None = None) -> list[Path]:
    """Remove the oldest flight folders until all of them together are within max_bytes (the
    folder `keep`, the flight in progress, is never removed). Returns what was removed."""
    dirs = flight_dirs(root)
    sizes = {p: _size(p) for p in dirs}
    total = sum(sizes.values())
    removed = []
    for p in dirs:
        if total <= max_bytes:
            break
        if keep is not None and p.resolve() == Path(keep).resolve():
            continue
        shutil.rmtree(p, ignore_errors=True)
        total -= sizes[p]
        removed.append(p)
    return removed


__all__ = ["new_flight_dir", "flight_dirs", "prune"]
