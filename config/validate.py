"""The one way every layer reads files and checks values.

* ``read_toml`` reads a TOML file with every failure an :class:`InvalidConfig` naming the
  file; ``short_repr`` keeps a reason readable whatever the input was;
* the value checks, one set for every layer: :func:`number` (finite, within a range whose
  ends may be open, under a magnitude cap), :func:`integer`, :func:`positive` and the
  non-numeric :func:`choice`, :func:`text`, :func:`boolean`, :func:`numbers`,
  :func:`strings`, :func:`integers`. Each takes ``error``, the class it raises: the
  field file raises :class:`~shovel.config.errors.InvalidField`, a goal request
  :class:`~shovel.config.errors.InvalidGoal`, the configuration :class:`InvalidConfig`;
* the one strict table reader, :func:`read_table`: a settings dataclass (fields declared
  with :func:`setting`, :func:`table` or :func:`flat`) from a TOML table, refusing an
  unknown key with its name and the allowed ones, checking every value by its field's
  check, taking the defaults for the rest. :func:`as_table` is its inverse.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import MISSING, field, fields, is_dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any, TypeVar

from shovel.config.errors import InvalidConfig, ShovelError

T = TypeVar("T")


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


# -- the value checks ------------------------------------------------------------------

def _bounds(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool,
            unit: str) -> str:
    """``> 0``, ``>= 0.1 s``, ``in 1 .. 500``, ``in (0, 1]``: the range in words."""
    if lo is not None and hi is not None:
        if lo_open or hi_open:
            return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}{unit}"
        return f"in {lo:g} .. {hi:g}{unit}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}{unit}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi:g}{unit}"
    return ""


def number(v: Any, what: str, *, lo: float | None = None, hi: float | None = None,
           lo_open: bool = False, hi_open: bool = False, cap: float | None = None,
           cap_name: str = "magnitude", unit: str = "",
           error: type[ShovelError] = InvalidConfig) -> float:
    """``v`` as a float: a real number (not a bool), finite, of magnitude at most ``cap``
    and within ``lo .. hi`` (each end closed unless ``lo_open``/``hi_open``).

    ``what`` names the value in the message (``"rig.toml: [daemon] settle_time"``,
    ``"f.json: obstacle 3: min: element 1"``); ``unit`` follows the bounds in it and
    ``cap_name`` says what the cap is (``"coordinate magnitude"``).
    """
    rng = _bounds(lo, hi, lo_open, hi_open, f" {unit}" if unit else "")
    need = f"; it must be a number {rng}" if rng else ""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise error(f"{what} is not a number ({short_repr(v)}){need}")
    try:
        f = float(v)
    except OverflowError:  # an integer beyond the float range
        raise error(f"{what} is too large ({short_repr(v)}){need}") from None
    if not math.isfinite(f):
        raise error(f"{what} is not finite ({short_repr(v)}){need}")
    if cap is not None and abs(f) > cap:
        raise error(f"{what} ({f:g}) exceeds the largest {cap_name}, {cap:g}")
    if (lo is not None and (f <= lo if lo_open else f < lo)) or \
            (hi is not None and (f >= hi if hi_open else f > hi)):
        raise error(f"{what} must be a number {rng}, got {f:g}")
    return f


def positive(v: Any, what: str, *, allow_zero: bool = False, unit: str = "",
             error: type[ShovelError] = InvalidConfig) -> float:
    """``v`` as a float, finite and > 0 (>= 0 with ``allow_zero``)."""
    return number(v, what, lo=0.0, lo_open=not allow_zero, unit=unit, error=error)


def integer(v: Any, what: str, *, lo: int | None = None, hi: int | None = None,
            error: type[ShovelError] = InvalidConfig) -> int:
    """``v``, an integer (not a bool, not a float) within ``lo .. hi`` (inclusive)."""
    rng = _bounds(lo, hi, False, False, "")
    if isinstance(v, bool) or not isinstance(v, int) or \
            (lo is not None and v < lo) or (hi is not None and v > hi):
        raise error(f"{what} must be an integer{' ' + rng if rng else ''}, "
                    f"got {short_repr(v)}")
    return v


def choice(v: Any, what: str, *, options: tuple, error: type[ShovelError] = InvalidConfig
           ) -> Any:
    """``v``, one of ``options``."""
    if isinstance(v, bool) or v not in options:
        raise error(f"{what} must be one of {', '.join(map(str, options))}, "
                    f"got {short_repr(v)}")
    return v


def text(v: Any, what: str, *, forbid: str = "\x00", empty: bool = True,
         error: type[ShovelError] = InvalidConfig) -> str:
    """``v``, a string without any character of ``forbid`` (and not empty unless
    ``empty``)."""
    if not isinstance(v, str) or (not empty and not v) or any(c in v for c in forbid):
        shown = ", ".join(repr(c) for c in forbid)
        raise error(f"{what} must be a {'non-empty ' if not empty else ''}string"
                    f"{f' without {shown}' if forbid else ''}, got {short_repr(v)}")
    return v


def boolean(v: Any, what: str, *, error: type[ShovelError] = InvalidConfig) -> bool:
    """``v``, ``true`` or ``false``."""
    if not isinstance(v, bool):
        raise error(f"{what} must be true or false, got {short_repr(v)}")
    return v


def _sequence(v: Any, what: str, n: int | None, error: type[ShovelError]) -> list:
    if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n):
        raise error(f"{what} must be a list of {n if n is not None else ''}"
                    f"{' ' if n is not None else ''}values, got {short_repr(v)}")
    return list(v)


def numbers(v: Any, what: str, *, n: int | None = None,
            error: type[ShovelError] = InvalidConfig, **limits: Any) -> tuple[float, ...]:
    """``v``, a list of ``n`` (any number if None) values that each pass :func:`number`
    with ``limits``, as a tuple of floats."""
    return tuple(number(x, f"{what}: element {k}", error=error, **limits)
                 for k, x in enumerate(_sequence(v, what, n, error)))


def integers(v: Any, what: str, *, error: type[ShovelError] = InvalidConfig,
             **limits: Any) -> tuple[int, ...]:
    """``v``, a list of integers that each pass :func:`integer`, as a tuple."""
    return tuple(integer(x, f"{what}: element {k}", error=error, **limits)
                 for k, x in enumerate(_sequence(v, what, None, error)))


def strings(v: Any, what: str, *, one: bool = False,
            error: type[ShovelError] = InvalidConfig) -> tuple[str, ...]:
    """``v``, a list of strings (or with ``one`` a single string), as a tuple."""
    if one and isinstance(v, str):
        return (v,)
    return tuple(text(x, f"{what}: element {k}", error=error)
                 for k, x in enumerate(_sequence(v, what, None, error)))


# -- settings dataclasses and the strict table reader ----------------------------------

Check = Callable[[Any, str], Any]


def setting(default: Any = MISSING, check: Callable[..., Any] | None = None, /, *,
            factory: Callable[[], Any] | None = None, **limits: Any) -> Any:
    """A field of a settings dataclass: its default (none: the key is required, or
    ``factory`` for a mutable one) and the check :func:`read_table` applies to a value
    given for it, ``check(value, what, **limits)``, whose result is stored."""
    meta = {"check": partial(check, **limits) if check is not None else None}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def table(cls: type) -> Any:
    """A field holding the settings dataclass ``cls`` read from the sub-table of the
    field's name (``[driver.loopback]`` in ``[driver]``); the sub-table inherits the
    parent's :func:`flat` settings of the same name, which its own keys override."""
    return field(default_factory=cls, metadata={"table": cls})


def flat(cls: type) -> Any:
    """A field holding the settings dataclass ``cls`` whose keys sit in the table itself
    (the safety settings among ``[driver]``'s keys)."""
    return field(default_factory=cls, metadata={"flat": cls})


def _keys(cls: type, given: Mapping[str, Any] | None = None) -> list[str]:
    """The keys a table of ``cls`` may hold (all but the ``given`` fields), in the order
    of its fields."""
    out: list[str] = []
    for f in fields(cls):
        if f.init and f.name not in (given or {}):
            out += _keys(f.metadata["flat"]) if "flat" in f.metadata else [f.name]
    return out


def refuse_unknown(table: Mapping, allowed: list[str], where: str,
                   what: str = "setting(s)") -> None:
    """:class:`InvalidConfig` naming every key of ``table`` not in ``allowed`` (``what``
    they are) and listing the allowed ones."""
    unknown = sorted(str(k) for k in table if k not in allowed)
    if unknown:
        raise InvalidConfig(f"{where}: unknown {what} {short_repr(', '.join(unknown), 200)}; "
                            f"allowed: {', '.join(allowed)}")


def sub_where(where: str, name: str) -> str:
    """The ``where`` of a sub-table: ``f: [driver]`` -> ``f: [driver.can]``."""
    return f"{where[:-1]}.{name}]" if where.endswith("]") else f"{where}.{name}"


def read_table(cls: type[T], tbl: Any, where: str, *, base: T | None = None,
               inherit: Mapping[str, Any] | None = None, **given: Any) -> T:
    """The settings dataclass ``cls`` from the TOML table ``tbl``: the one strict reader.

    Parameters
    ----------
    cls
        A dataclass whose fields are declared with :func:`setting`, :func:`table` or
        :func:`flat`; if it has a ``check(where)`` method, that runs last (the rules
        between fields).
    tbl
        The decoded table. A key that names no field is refused with its name and the
        allowed ones; every value passes its field's check (a typed
        :class:`InvalidConfig` naming ``where`` and the key otherwise).
    where
        What the table is, for messages: ``"config/rig.toml: [daemon]"``, or
        ``"[mpc]"`` for keyword overrides.
    base
        Settings the keys of ``tbl`` override (``dataclasses.replace`` with checked
        values); without it the fields not in ``tbl`` take their defaults, and a field
        without a default is required.
    inherit
        Values for :func:`flat` fields that the table's own keys override (a sub-table
        inherits its parent's).
    **given
        Fields not read from the table (``AxisConfig.name``, from the table's header).
    """
    if not isinstance(tbl, Mapping):
        raise InvalidConfig(f"{where} must be a table, got {short_repr(tbl)}")
    refuse_unknown(tbl, _keys(cls, given), where)
    mine = [f for f in fields(cls) if f.init and f.name not in given]
    mine.sort(key=lambda f: "flat" not in f.metadata)    # a sub-table inherits these
    values: dict[str, Any] = {}
    for f in mine:
        if "flat" in f.metadata:
            sub = f.metadata["flat"]
            start = (inherit or {}).get(f.name, getattr(base, f.name, None))
            part = {k: tbl[k] for k in _keys(sub) if k in tbl}
            values[f.name] = read_table(sub, part, where, base=start)
        elif "table" in f.metadata:
            if f.name in tbl or base is None:
                sub = f.metadata["table"]
                down = {g.name: values[g.name] for g in mine if "flat" in g.metadata}
                values[f.name] = read_table(sub, tbl.get(f.name, {}), sub_where(where, f.name),
                                            base=getattr(base, f.name, None), inherit=down)
        elif f.name in tbl:
            check = f.metadata.get("check")
            v = tbl[f.name]
            values[f.name] = check(v, f"{where} {f.name}") if check is not None else v
        elif base is None and f.default is MISSING and f.default_factory is MISSING:
            raise InvalidConfig(f"{where}: missing {f.name}")
    out = replace(base, **values) if base is not None else cls(**given, **values)
    if callable(getattr(out, "check", None)):
        out.check(where)
    return out


def as_table(obj: Any) -> dict[str, Any]:
    """The table :func:`read_table` reads back into ``obj`` (unset ``None`` fields left
    out): to check settings built in code, or loaded from a record, as if from a file."""
    out: dict[str, Any] = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if "flat" in f.metadata:
            out.update(as_table(v))
        elif "table" in f.metadata:
            out[f.name] = as_table(v)
        elif isinstance(v, Mapping):     # e.g. the CAN channels: a table of tables
            out[f.name] = {k: as_table(x) if is_dataclass(x) else x for k, x in v.items()}
        elif v is not None:
            out[f.name] = v
    return out
