"""Hardware behind one small interface (the python-can idea).

A :class:`Driver` has ``open``, ``read``, ``write``, ``stop``, ``close``, ``health``, and
optional capabilities with defaults (``reset``, a stepped clock, fault injection);
:class:`SafeDriver` adds the one safety layer every back end shares. One module per back
end (:mod:`.loopback`, :mod:`.rt100_serial` with :mod:`.rt100_protocol`, :mod:`.can_io`
with :mod:`.pwm`), chosen by name from the rig's ``[driver] kind`` (:func:`make_driver`).
"""

from shovel.drivers.base import Driver, Health, Reading, SafeDriver
from shovel.drivers.registry import DRIVERS, driver_class, make_driver

__all__ = ["DRIVERS", "Driver", "Health", "Reading", "SafeDriver", "driver_class",
           "make_driver"]
