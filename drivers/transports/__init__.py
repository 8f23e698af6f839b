"""Transports move bytes or CAN frames and translate OS errors into ours. Nothing else.

:class:`~drivers.transports.base.Transport` (python-can's ``BusABC`` shape) owns the read
timeout, supervision and reopening with back-off; a backend implements ``_open``, ``_read``,
``_close`` (and ``_write``/``_send`` for outputs). Backends are found by the config's ``type``
in :mod:`drivers.transports.registry`: ``serial``, ``udp``, ``can`` (python-can), ``pty``.
"""
