"""hil — the bench: launcher and supervisor, the virtual CAN bus, fault injection, tools.

The virtual CAN bus lives in :mod:`hil.vcan`: one arbiter process per run hosts a zenoh
router and one wire model per bus (:mod:`hil.vcan.arbiter`); every process opens a bus with
``can.Bus(interface="hil", channel="sail0", ...)`` (:mod:`hil.vcan.interface`). The
command line is :mod:`hil.cli` (``hil canbus``, ``hil candump``, ``hil cansend``).

Exceptions::

    HilError                       base of every error this package raises on purpose
     ├── ConfigError (ValueError)  a bad setting; the message names it, its value and what
     │                             to use instead
     ├── WireFormatError (ValueError)
     │                             a zenoh payload that does not decode as the message
     │                             type it was read as (schema version, length, fields)
     └── VcanError                 the virtual CAN bus cannot do what was asked
          ├── VcanInitializationError (also can.CanInitializationError)
          │    │                   no arbiter at the endpoint, node name taken, attach
          │    │                   timed out
          │    └── VcanUnknownChannelError (also ConfigError)
          │                        the arbiter serves no such channel (a bad setting:
          │                        ``hil candump`` exits with status 2)
          └── VcanOperationError (also can.CanOperationError)
                                   a frame invalid before it leaves, a closed bus

The ``Vcan*`` leaves are defined in :mod:`hil.vcan.interface` (they derive from
python-can's exceptions as well, so callers of ``can.Bus`` catch them the python-can way);
the rest here, so importing :mod:`hil` stays cheap.
"""

from __future__ import annotations

__all__ = ["ConfigError", "HilError", "VcanError", "WireFormatError"]


class HilError(Exception):
    """Base class of the errors raised by hil."""


class ConfigError(HilError, ValueError):
    """A setting is invalid; the message names the setting, the value and what is expected."""


class WireFormatError(HilError, ValueError):
    """A payload does not decode as the message type it was read as."""


class VcanError(HilError):
    """The virtual CAN bus cannot do what was asked."""
