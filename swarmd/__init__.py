"""swarmd: a UWB swarm ranging daemon.

Pure protocol cores live in :mod:`swarmd.mac` (ranging, TDMA) and
:mod:`swarmd.estimation`; I/O lives in :mod:`swarmd.backends` and the runtime.
"""

__version__ = "0.1.0"
