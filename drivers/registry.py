"""Back ends by name (the python-can idea): the rig's ``[driver] kind`` picks one.

``[driver]`` in config/rig.toml holds ``kind`` and the safety settings shared by every
back end; ``[driver.KIND]`` holds that back end's own settings (and may override the
shared ones); keyword arguments of :func:`make_driver` override both. All of them are
read, typed and checked, in :mod:`shovel.config.settings` (:class:`DriverConfig`); a back
end takes its own with :func:`~shovel.drivers.base.driver_settings`.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from shovel.config.errors import InvalidConfig
from shovel.drivers.base import SafeDriver

if TYPE_CHECKING:
    from shovel.config.rig import RigConfig

#: name -> (module, class); modules are imported only when their back end is chosen
DRIVERS: dict[str, tuple[str, str]] = {
    "loopback": ("shovel.drivers.loopback", "LoopbackDriver"),
    "serial": ("shovel.drivers.rt100_serial", "RT100SerialDriver"),
    "can": ("shovel.drivers.can_io", "CANIODriver"),
    "canopen": ("shovel.drivers.canopen_io", "CANopenDriver"),
}


def driver_class(kind: str) -> type[SafeDriver]:
    """The class registered under ``kind``; :class:`InvalidConfig` for an unknown name."""
    if kind not in DRIVERS:
        raise InvalidConfig(f"unknown driver {kind!r} (one of {', '.join(DRIVERS)})")
    module, name = DRIVERS[kind]
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise InvalidConfig(f"driver {kind!r} is not available: {e}") from None


def make_driver(cfg: RigConfig, kind: str | None = None, **options: Any) -> SafeDriver:
    """A driver for the rig ``cfg`` (not yet open).

    Parameters
    ----------
    cfg
        The rig configuration.
    kind
        ``"loopback"``, ``"serial"``, ``"can"`` or ``"canopen"``; default ``[driver] kind``
        (loopback).
    **options
        Settings of the back end and of the safety layer, over those in the config.
    """
    if kind is None:
        kind = cfg.driver.kind
    if not isinstance(kind, str):
        raise InvalidConfig(f"{cfg.path}: [driver] kind must be a string")
    return driver_class(kind)(cfg, **options)
