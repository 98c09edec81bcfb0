"""HIL-side errors (protocol, transport, timing, stop); all derive from the project's root error.

Shared by the transports (:mod:`hil.can`) and the loops (:mod:`hil.loops`), which raise
and catch them without knowing each other.
"""

from controller.errors import ArcHilError


class ProtocolError(ArcHilError):
    """A CAN frame could not be encoded or was rejected on decoding."""


class TransportError(ArcHilError):
    """The bus or link failed (could not open, send or receive)."""


class SensorTimeoutError(ArcHilError):
    """A sensor frame (or a lockstep answer) did not arrive within its timeout."""


class DeviceFault(ArcHilError):
    """A rig device reported or showed a fault mid-run: an EMCY, its heartbeat missing past
    the consumer time, or its NMT state no longer OPERATIONAL."""


class StopRequested(ArcHilError):
    """A stop was requested (SIGTERM, operator) while a link waited for the plant."""


class TelemetryError(ArcHilError):
    """A telemetry sink could not be opened (file, viewer, URL) or an .rrd could not be read."""
