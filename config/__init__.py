"""The bottom layer: the rig's typed configuration, the error tree, and the shipped files.

Everything above (planning, drivers, the daemon, ident, the CLI) takes its settings from
here and raises the errors of :mod:`shovel.config.errors`; nothing here imports them.

* :mod:`~shovel.config.rig`: ``load_config`` → :class:`RigConfig` (the rig's own tables:
  ``[rig]``, ``[plane]``, ``[axes.NAME]``, ``[models]``, ``[field]``, ``[limits]``, and
  every component's settings, typed: ``cfg.driver``, ``cfg.daemon``, ``cfg.log``,
  ``cfg.bus``, ``cfg.mpc``, ``cfg.ident``);
* :mod:`~shovel.config.settings`: the components' settings dataclasses, one per table,
  each field documented (units, default, meaning);
* :mod:`~shovel.config.errors`: every typed failure, one class per error code;
* :mod:`~shovel.config.validate`: ``read_toml``, the one set of value checks every layer
  uses (parameterized by the error class it raises) and the one strict table reader;
* the shipped files, installed as package data: ``rig.toml`` (the default, runnable rig),
  ``rig3d.toml``, ``models/`` (App. D), ``fields/`` (the report's scenarios), ``zenoh/``.
"""

from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent
FIELDS_DIR = CONFIG_DIR / "fields"
MODELS_DIR = CONFIG_DIR / "models"

from shovel.config.errors import InvalidConfig, ShovelError  # noqa: E402
from shovel.config.rig import AxisConfig, RigConfig, default_config_path, load_config  # noqa: E402
from shovel.config.settings import (  # noqa: E402
    AxisGains,
    IdentSettings,
    MPCConfig,
    ident_settings,
    with_overrides,
)

__all__ = ["CONFIG_DIR", "FIELDS_DIR", "MODELS_DIR", "AxisConfig", "AxisGains",
           "IdentSettings", "InvalidConfig", "MPCConfig", "RigConfig", "ShovelError",
           "default_config_path", "ident_settings", "load_config", "with_overrides"]
