"""The daemon: the fixed-rate loop (:mod:`.loop`) and the requests it serves
(:mod:`.requests`), its lifecycle and faults (:mod:`.lifecycle`), the Zenoh bus
(:mod:`.bus`), the MCAP logger (:mod:`.logger`), goals and the planner process
(:mod:`.goals`), sd_notify and real-time set-up, and the whole put together
(:mod:`.daemon`). The ``shovel`` command line sits on top, in :mod:`shovel.daemon.cli`;
nothing else here imports it."""
