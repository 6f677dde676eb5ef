"""`companion run --config FILE`: the service's settings in TOML, checked key by key.

    connect = "udpin:0.0.0.0:14540"     # pymavlink connection string
    allocator = "timeopt"               # timeopt | learned | learned+refine | optimal | bgd | tvp
    corridor = 2.0                      # m either side of the drawn lines
    rate = 50.0                         # setpoint rate, Hz
    arm = false                         # arm and take off ourselves
    stray = 8.0                         # m from the setpoint before hold is requested
    signing_key = "/etc/companion/signing.key"
    target_system = 1
    mission_wait = 600.0                # s, give up waiting for a mission
    [limits]                            # override the autopilot's mission settings (capped by its maxima)
    vmax = 5.0                          # also amax, jmax, v_up, v_down
    [log]
    directory = "/var/lib/companion/flights"   # a new folder per flight: tlog, report.html, summary.txt
    max_mb = 2000                       # oldest flight folders removed past this total

A command-line flag given explicitly wins over the file; the file wins over the built-in
defaults. Every mistake (unknown key, wrong type, out of range) is one sentence naming the file
and the key.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - 3.10
    import tomli as tomllib


class ConfigError(ValueError):
    """A config file the service cannot run with; the message says what and how to fix it."""


# key -> (type, lo, hi) ; lo/hi None: no range; type str/bool/float/int
TOP = {
    "connect": (str, None, None),
    "allocator": (str, None, None),
    "corridor": (float, 0.1, 1000.0),
    "rate": (float, 2.0, 200.0),
    "arm": (bool, None, None),
    "stray": (float, 0.5, 1000.0),
    "signing_key": (str, None, None),
    "target_system": (int, 1, 255),
    "mission_wait": (float, 0.0, 1e7),
}
LIMITS = {name: (float, 1e-3, 1000.0) for name in ("vmax", "amax", "jmax", "v_up", "v_down")}
LOG = {"directory": (str, None, None), "max_mb": (float, 1.0, 1e7)}
SECTIONS = {"limits": LIMITS, "log": LOG}


def _check(path: Path, where: str, key: str, value, spec) -> object:
    kind, lo, hi = spec
    name = f"{where}{key}"
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: {name} must be true or false, not {value!r}.")
        return value
    if kind is str:
        if not isinstance(value, str) or not value.strip():
            raise ConfigError(f"{path}: {name} must be a non-empty string in quotes, not {value!r}.")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind is int and not isinstance(value, int)):
        what = "a whole number" if kind is int else "a number"
        raise ConfigError(f"{path}: {name} must be {what}, not {value!r}.")
    if not math.isfinite(value) or (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{path}: {name} = {value!r} is out of range; use {lo:g}..{hi:g}.")
    return kind(value)


def load_config(path: str | Path) -> dict:
    """The file's settings as a flat dict (limits.vmax -> "vmax", log.directory -> "log_dir",
    log.max_mb -> "log_max_mb"); relative paths are taken relative to the file's folder."""
    from companion.flight.planning import ALLOCATORS
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such config file; give the path of a TOML file (see deploy/companion.toml).") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read the config file ({e.strerror}).") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: not valid TOML ({e}); fix the line it names.") from None
    out: dict = {}
    for key, value in raw.items():
        if key in SECTIONS:
            if not isinstance(value, dict):
                raise ConfigError(f"{p}: {key} must be a table ([{key}]), not a value.")
            spec = SECTIONS[key]
            for sub, v in value.items():
                if sub not in spec:
                    raise ConfigError(f"{p}: unknown key '{sub}' in [{key}]; the keys there are "
                                      f"{', '.join(spec)}.")
                out[{"directory": "log_dir", "max_mb": "log_max_mb"}.get(sub, sub)] = _check(p, f"{key}.", sub, v,
                                                                                          spec[sub])
        elif key in TOP:
            out[key] = _check(p, "", key, value, TOP[key])
        else:
            raise ConfigError(f"{p}: unknown key '{key}'; the keys are {', '.join(TOP)} and the tables "
                              f"[{'], ['.join(SECTIONS)}].")
    if "allocator" in out and out["allocator"] not in ALLOCATORS:
        raise ConfigError(f"{p}: allocator = {out['allocator']!r} is not one of {', '.join(ALLOCATORS)}.")
    for key in ("signing_key", "log_dir"):
        if key in out and not Path(out[key]).expanduser().is_absolute():
            out[key] = str((p.parent / Path(out[key]).expanduser()).resolve())
    return out


def merged(args, file_settings: dict, defaults: dict) -> dict:
    """flag (when given: not None / True) > file > default, for every key of `defaults`."""
    out = {}
    for key, default in defaults.items():
        flag = getattr(args, key, None)
        if flag is not None and flag is not False:
            out[key] = flag
        elif key in file_settings:
            out[key] = file_settings[key]
        else:
            out[key] = default
    return out


__all__ = ["ConfigError", "load_config", "merged"]
