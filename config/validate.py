"""The one way the configuration layer reads files and checks values.

``read_toml`` reads a TOML file with every failure an :class:`InvalidConfig` naming the
file; ``short_repr`` keeps a reason readable whatever the input was.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from shovel.config.errors import InvalidConfig


def short_repr(v: Any, n: int = 60) -> str:
    """``repr(v)`` cut to ``n`` characters (a reason stays readable whatever the input)."""
    if isinstance(v, (dict, list, tuple)):  # never repr a container: it may nest deeply
        return f"<{type(v).__name__} of {len(v)}>"
    try:
        r = repr(v[: n + 1] if isinstance(v, str) else v)
    except ValueError:  # an integer of more digits than Python will print
        return f"<{type(v).__name__}>"
    return r if len(r) <= n else r[:n] + "..."


def read_toml(p: Path, what: str) -> dict:
    """The decoded TOML file ``p``; every way it can fail is an :class:`InvalidConfig`
    naming the file (``what`` says what it should have been)."""
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise InvalidConfig(f"{p}: no such {what}") from None
    except tomllib.TOMLDecodeError as e:
        raise InvalidConfig(f"{p}: not valid TOML: {e}") from None
    except ValueError as e:  # e.g. an integer of more digits than Python converts
        raise InvalidConfig(f"{p}: not valid TOML: {str(e)[:200]}") from None
    except RecursionError:
        raise InvalidConfig(f"{p}: not valid TOML: nested too deeply") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InvalidConfig(f"{p}: cannot read: {e}") from None

