"""Async device drivers over real transports, and the simulated rig in :mod:`drivers.sim`.

Every driver is an async context manager whose ``close()`` is safe to call twice;
every failure a driver reports is a :class:`drivers.faults.DeviceFault`.
"""

from drivers.faults import DeviceFault

__all__ = ["DeviceFault"]
