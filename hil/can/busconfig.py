"""Bus configuration the python-can way, and opening a bus.

Command-line options ``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``, ``--fd``,
``--data-bitrate`` and ``--bus-context`` are explicit settings; whatever they leave out
comes from python-can's own layers: the environment (``CAN_INTERFACE``, ``CAN_CHANNEL``,
``CAN_BITRATE``, ``CAN_CONFIG``) and its config file (``~/.canrc``, ``~/.can``, ``/etc/can.conf``,
section chosen by ``--bus-context``). So ``socketcan``/``vcan0`` on a desk, ``can0`` on the
rig and ``virtual`` or the loopback hub in tests are a setting, never code.

Only the command line builds a bus; everything else takes a ``can.BusABC``.
"""

from __future__ import annotations

import argparse
import errno
import ipaddress
import time
import urllib.parse
from typing import Any

import can

from controller.errors import ConfigError
from hil.errors import TransportError

#: python-can-remote: the hub must be on this machine (loopback only).
REMOTE_INTERFACE = "remote"

#: Lockstep's dead-peer timeout [s of wall time]. A lockstep run is a simulation: plant time
#: moves only when both sides have answered, so every age that decides its outcome is in
#: plant time (CANopen heartbeats, sensor ages), and the wall clock only tells a peer that is
#: gone from one that is slow (a busy host, a process stopped for a while, a laptop that
#: suspends). The controller's wait for its next sample and the emulated valve's watchdog use
#: this by default in lockstep; real time keeps a real valve's 0.1 s.
DEAD_PEER_S = 2.0


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add python-can's usual bus options to ``parser``."""
    g = parser.add_argument_group("CAN bus (unset options come from CAN_* variables and python-can's config file)")
    g.add_argument("-i", "--interface", help="python-can interface: socketcan, virtual, remote, pcan, ...")
    g.add_argument("-c", "--channel", help="channel: vcan0, can0, ws://127.0.0.1:PORT/ for the remote hub, ...")
    g.add_argument("-b", "--bitrate", type=int, help="nominal bit rate in bit/s")
    g.add_argument("--fd", action="store_true", default=None, help="CAN FD")
    g.add_argument("--data-bitrate", type=int, help="CAN FD data-phase bit rate in bit/s")
    g.add_argument("--bus-context", help="section of python-can's config file to use")


def bus_config_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The explicit bus settings given on the command line (None values left out)."""
    config = {"interface": args.interface, "channel": args.channel, "bitrate": args.bitrate,
              "fd": args.fd, "data_bitrate": args.data_bitrate,
              "config_context": getattr(args, "bus_context", None)}
    return {k: v for k, v in config.items() if v is not None}


def check_remote_channel(channel: str) -> None:
    """Refuse a python-can-remote URL that does not point at a loopback address.

    Raises:
        ConfigError: the URL is not ws(s)://LOOPBACK:PORT/.
    """
    url = urllib.parse.urlparse(channel)
    host = url.hostname or ""
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if url.scheme not in ("ws", "wss") or not loopback:
        raise ConfigError(f"remote hub channel {channel!r}: use ws://127.0.0.1:PORT/ "
                          "(the hub is only ever reached on loopback)")


def resolved_config(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` completed from python-can's environment variables and config file."""
    explicit = dict(config)
    context = explicit.pop("config_context", None)
    try:
        return dict(can.util.load_config(config=explicit, context=context))
    except can.CanInterfaceNotImplementedError as exc:
        if not can.util.load_environment_config().get("interface") and not explicit.get("interface"):
            raise ConfigError("no CAN interface configured: pass -i/--interface (e.g. virtual, "
                              "socketcan, remote) or set CAN_INTERFACE or python-can's config "
                              "file") from exc
        raise ConfigError(f"unknown CAN interface: {exc}") from exc
    except ValueError as exc:        # e.g. CAN_CONFIG that is not JSON
        raise ConfigError(f"bad python-can configuration: {exc}") from exc


def open_bus(config: dict[str, Any], *, can_filters: list[dict] | None = None,
             receive_own_messages: bool = False) -> can.BusABC:
    """Open the bus described by ``config`` (explicit settings; python-can fills the rest).

    Filters are passed to the constructor (python-can-remote ignores ``set_filters`` after
    connecting; socketcan installs them in the kernel).

    Raises:
        ConfigError: no interface configured, or a remote hub off loopback.
        TransportError: python-can could not open the bus.
    """
    full = resolved_config(config)
    if not full.get("interface"):
        raise ConfigError("no CAN interface configured: pass -i/--interface (e.g. virtual, "
                          "socketcan, remote) or set CAN_INTERFACE or python-can's config file")
    if full["interface"] == REMOTE_INTERFACE:
        check_remote_channel(str(full.get("channel", "")))
    kwargs = {k: v for k, v in full.items() if v is not None}
    if can_filters is not None:
        kwargs["can_filters"] = can_filters
    if receive_own_messages:
        kwargs["receive_own_messages"] = True
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise TransportError(f"cannot open CAN bus {full.get('interface')}:{full.get('channel')}: "
                             f"{exc}") from exc


def _transport_errors() -> tuple[type[BaseException], ...]:
    errors: list[type[BaseException]] = [can.CanError, OSError]
    try:
        from can_remote.websocket import WebsocketClosed
    except ImportError:
        pass
    else:
        errors.append(WebsocketClosed)
    return tuple(errors)


#: What a bus's send/recv raises when its transport fails: python-can's errors, OS errors,
#: and python-can-remote's ``WebsocketClosed`` (a bare Exception raised when the hub dies).
TRANSPORT_ERRORS: tuple[type[BaseException], ...] = _transport_errors()


def safe_shutdown(bus: can.BusABC | None) -> None:
    """Shut ``bus`` down, tolerating a second call and a dead remote hub."""
    if bus is None:
        return
    try:
        bus.shutdown()
    except Exception:  # python-can-remote 0.3.0 raises from shutdown when the hub died
        # Mark it shut down anyway, so BusABC.__del__ does not try (and print) again.
        bus._is_shutdown = True


#: A full transmit queue (socketcan's ENOBUFS) is retried this many times, this far apart,
#: before the send counts as failed: a transient burst (another node hogging the bus) rides
#: through, a queue that stays full does not.
SEND_RETRIES = 5
SEND_RETRY_WAIT_S = 1e-4


def transmit_queue_full(exc: BaseException) -> bool:
    """The send failed because the transmit queue is full (ENOBUFS), not because the bus is gone."""
    code = getattr(exc, "error_code", None)
    if code is None and isinstance(exc, OSError):
        code = exc.errno
    if code is None and isinstance(exc.__cause__, OSError):
        code = exc.__cause__.errno
    return code == errno.ENOBUFS


def send_retrying(bus: can.BusABC, msg: can.Message, *, retries: int = SEND_RETRIES,
                  wait_s: float = SEND_RETRY_WAIT_S) -> int:
    """``bus.send(msg)``, retried while the transmit queue is full; returns the retries used.

    Raises:
        whatever ``bus.send`` raises: at once for any other error, after ``retries`` retries
        for a full queue.
    """
    for attempt in range(retries + 1):
        try:
            bus.send(msg)
            return attempt
        except TRANSPORT_ERRORS as exc:
            if attempt == retries or not transmit_queue_full(exc):
                raise
            time.sleep(wait_s)
    return retries
