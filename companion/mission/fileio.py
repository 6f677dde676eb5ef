"""Opening files a user names on the command line, with one clear sentence per failure."""
from __future__ import annotations

import os
from pathlib import Path


def read_head(path: str | os.PathLike, n: int, error: type[Exception], directory_hint: str) -> bytes:
    """The first `n` bytes of `path` (b"" when empty); opening failures raise `error`."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            return f.read(n)
    except FileNotFoundError:
        raise error(f"{p}: no such file; check the path.") from None
    except IsADirectoryError:
        raise error(f"{p} is a directory; {directory_hint}.") from None
    except OSError as e:
        raise error(f"{p} cannot be read ({e.strerror}); check its permissions.") from None
