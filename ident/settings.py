"""The experiment's settings (``[ident]`` in rig.toml): the stabilizing controller's gains
per axis, the excitation and the analysis (report §3).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING, Any

from shovel.config.errors import InvalidConfig

if TYPE_CHECKING:
    from shovel.config.rig import RigConfig


@dataclass(frozen=True)
class AxisGains:
    """Gains of the stabilizing controller ``C(s) = kp + ki/s + kd s / (1 + s/ω_d)``.

    ``kp`` is in normalized input per count, ``ki`` per count-second, ``kd`` in
    input-seconds per count; ``derivative_corner`` is ``ω_d / 2π`` in Hz.
    """

    kp: float
    kd: float = 0.0
    ki: float = 0.0
    derivative_corner: float = 20.0


#: safe defaults (crossover near 1 Hz on the App. D models, phase margin above 60°)
DEFAULT_GAINS = AxisGains(kp=0.08, kd=0.0005)


@dataclass(frozen=True)
class IdentSettings:
    """Everything that defines an experiment and its analysis (``[ident]`` in rig.toml).

    Signal amplitudes are in the driver's units: ``noise_rms`` in normalized input,
    ``sine_amplitude`` and ``guard_counts`` in encoder counts.
    """

    rate: float = 1000.0                 # Hz, the experiment's own sampling rate
    duration: float = 60.0               # s measured (after the settle time)
    settle: float = 2.0                  # s of excitation discarded before measuring
    fade: float = 1.0                    # s of raised-cosine fade in (and out)
    noise_rms: float = 0.4               # RMS of the shaped noise w
    noise_corner: float = 20.0           # Hz, corner of the 2nd-order low-pass (§3)
    sine_amplitude: float = 10.0         # counts, the reference sine r
    sine_frequency: float = 0.25         # Hz
    guard_counts: float = 100.0          # keep at least this far from the end-stops
    approach_speed: float = 0.5          # fraction of the axis's max_velocity
    center: float | None = None          # counts; None: nearest feasible to the start
    seed: int = 0
    excitation: str = "noise"            # "noise" or "sines" (the sine-only check, §3)
    sine_check: tuple[float, ...] = (1.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0)  # Hz
    # analysis (frf.py, fit.py)
    resolution: float = 0.25             # Hz, Welch segment length = 1/resolution
    band: tuple[float, float] = (0.5, 20.0)  # Hz, the band the fit may use
    min_coherence: float = 0.5           # bins below it (S or PS) are not fitted
    order: int = 4                       # poles, the integrator included
    zeros: int | None = None             # None: order - 2 (relative degree 2)
    prune: bool = True                   # drop pole-zero pairs the data do not support
    gains: Mapping[str, AxisGains] = field(default_factory=dict)

    def gains_for(self, axis: str) -> AxisGains:
        return self.gains.get(axis, DEFAULT_GAINS)

    def to_json(self) -> dict:
        d = asdict(self)
        d["gains"] = {a: asdict(g) for a, g in self.gains.items()}
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> IdentSettings:
        known = {f for f in cls.__dataclass_fields__}
        kw = {k: v for k, v in d.items() if k in known}
        kw["gains"] = {a: AxisGains(**g) for a, g in dict(kw.get("gains", {})).items()}
        for k in ("sine_check", "band"):
            if k in kw:
                kw[k] = tuple(kw[k])
        return cls(**kw)


def ident_settings(cfg: RigConfig, **overrides: Any) -> IdentSettings:
    """The ``[ident]`` table of the rig configuration, validated, with ``overrides``
    (keyword arguments whose value is ``None`` are ignored)."""
    tbl = dict(cfg.section("ident"))
    where = f"{cfg.path}: [ident]"
    gains: dict[str, AxisGains] = {}
    for ax in cfg.axes:
        g = tbl.pop(ax, None)
        if g is None:
            continue
        if not isinstance(g, dict):
            raise InvalidConfig(f"{where}.{ax}: must be a table of gains")
        unknown = set(g) - set(AxisGains.__dataclass_fields__)
        if unknown:
            raise InvalidConfig(f"{where}.{ax}: unknown gain(s) {', '.join(sorted(unknown))}")
        try:
            gains[ax] = AxisGains(**{k: float(v) for k, v in g.items()})
        except (TypeError, ValueError):
            raise InvalidConfig(f"{where}.{ax}: gains must be numbers") from None
    tables = [k for k, v in tbl.items() if isinstance(v, dict)]
    if tables:
        raise InvalidConfig(f"{where}.{tables[0]}: no such axis (axes: {', '.join(cfg.axes)})")
    known = set(IdentSettings.__dataclass_fields__) - {"gains"}
    unknown = set(tbl) - known
    if unknown:
        raise InvalidConfig(f"{where}: unknown setting(s) {', '.join(sorted(unknown))}")
    tbl.update({k: v for k, v in overrides.items() if v is not None})
    for k in ("sine_check", "band"):
        if k in tbl:
            tbl[k] = tuple(tbl[k])
    try:
        s = IdentSettings(gains=gains, **tbl)
    except TypeError as e:
        raise InvalidConfig(f"{where}: {e}") from None
    validate_settings(s, where)
    return s


def validate_settings(s: IdentSettings, where: str = "[ident]") -> None:
    """Raise :class:`InvalidConfig` for settings no experiment can have."""

    def num(name: str, lo: float = 0.0, strict: bool = True) -> float:
        v = getattr(s, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or (v <= lo if strict else v < lo):
            raise InvalidConfig(f"{where}: {name} must be a number {'>' if strict else '>='} "
                                f"{lo:g}, got {v!r}")
        return float(v)

    for k in ("rate", "duration", "noise_corner", "sine_frequency", "resolution"):
        num(k)
    for k in ("settle", "fade", "noise_rms", "sine_amplitude", "guard_counts"):
        num(k, strict=False)
    if not 0 < num("approach_speed") <= 1:
        raise InvalidConfig(f"{where}: approach_speed must be in (0, 1]")
    if not 0 <= num("min_coherence", strict=False) < 1:
        raise InvalidConfig(f"{where}: min_coherence must be in [0, 1)")
    if s.excitation not in ("noise", "sines"):
        raise InvalidConfig(f"{where}: excitation must be 'noise' or 'sines'")
    if s.noise_rms > 1:
        raise InvalidConfig(f"{where}: noise_rms {s.noise_rms} exceeds the input range [-1, 1]")
    if s.fade > s.settle + 1e-12:
        raise InvalidConfig(f"{where}: fade ({s.fade} s) must not exceed settle ({s.settle} s)")
    if s.duration * s.resolution < 2:
        raise InvalidConfig(f"{where}: duration {s.duration} s holds fewer than two Welch "
                            f"segments of 1/resolution = {1 / s.resolution:g} s")
    lo, hi = (s.band if len(s.band) == 2 else (math.nan, math.nan))
    if not (0 < lo < hi):
        raise InvalidConfig(f"{where}: band must be [fmin, fmax] with 0 < fmin < fmax")
    if s.excitation == "sines" and not s.sine_check:
        raise InvalidConfig(f"{where}: sine excitation needs sine_check frequencies")
    if any(not (isinstance(f, (int, float)) and 0 < f) for f in s.sine_check):
        raise InvalidConfig(f"{where}: sine_check frequencies must be numbers > 0")
    if not isinstance(s.order, int) or not 1 <= s.order <= 12:
        raise InvalidConfig(f"{where}: order must be an integer in 1..12 (poles, with the "
                            f"integrator)")
    if not isinstance(s.prune, bool):
        raise InvalidConfig(f"{where}: prune must be true or false")
    if s.zeros is not None and (not isinstance(s.zeros, int) or not 0 <= s.zeros < s.order):
        raise InvalidConfig(f"{where}: zeros must be an integer in 0..order-1")
    for ax, g in s.gains.items():
        for k in ("kp", "kd", "ki", "derivative_corner"):
            v = getattr(g, k)
            if not math.isfinite(v) or v < 0 or (k in ("kp", "derivative_corner") and v == 0):
                raise InvalidConfig(f"{where}.{ax}: {k} must be finite and "
                                    f"{'> 0' if k in ('kp', 'derivative_corner') else '>= 0'}")


def with_overrides(s: IdentSettings, **kw: Any) -> IdentSettings:
    """``s`` with the given fields replaced (``None`` values ignored), validated."""
    out = replace(s, **{k: v for k, v in kw.items() if v is not None})
    validate_settings(out)
    return out
