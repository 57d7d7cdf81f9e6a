"""The emulated dsPIC runtime: what binds a board's logic to CAN buses.

- :mod:`firmware.runtime.bus`: bus SPECs (``socketcan:vcan0``, ``pcan:PCAN_USBBUS1@500000``,
  ``loopback``), choosing a role's bus from a SPEC or python-can's configuration, and
  opening it (``parse_spec``, ``resolve_spec``, ``open_bus``, ``sniff_hint``).
- :mod:`firmware.runtime.node`: `Node`, one board on its buses, the wiring of the runtime's
  services, one module each: ``routing``, ``receive``, ``transmit``, ``timers``,
  ``clock``, ``supervision``, ``waiting``, ``stats`` (the poll's order is in its docstring).
- :mod:`firmware.runtime.scheduler`: every lock-step node in one process, deterministically.
- :mod:`firmware.runtime.loopback`: the host-only multicast fallback used where SocketCAN
  is missing (python-can interface ``loopback``); ``python -m firmware.runtime.loopback``
  dumps such a bus.

Nothing is imported here, so ``python -m firmware.runtime.loopback`` runs cleanly and
importing one runtime module does not drag in the others.
"""
