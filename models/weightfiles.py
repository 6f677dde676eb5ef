"""The shipped weights' folder and the checks every loader makes on a weight file (the fixed-time
allocators' and the time-optimal warm start's alike)."""
from __future__ import annotations

import json
from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
TIMEOPT_TASK = "timeopt_warmstart"   # metadata "task" of a warm-start model (fixed-time allocators have none)


class WeightsError(RuntimeError):
    """A shipped or given weight file cannot be used."""


def _fail(path: Path, what: str) -> WeightsError:
    return WeightsError(f"model weights {path}: {what}; reinstall the package to restore the shipped weights, or "
                        "retrain and export them with `python -m models.train --export <stem>`.")


def read_metadata(pt: Path) -> tuple[Path, dict]:
    """(metadata path, metadata) of a weight file; a missing file or bad JSON is refused in one sentence."""
    meta_path = pt.with_suffix(".json")
    if not pt.is_file():
        raise _fail(pt, "the file is missing")
    if not meta_path.is_file():
        raise _fail(meta_path, "the metadata file next to the weights is missing")
    try:
        return meta_path, json.loads(meta_path.read_text())
    except ValueError as exc:
        raise _fail(meta_path, f"the metadata is not valid JSON ({exc})") from None
