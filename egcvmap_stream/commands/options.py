"""What every command shares at its edge: option value checks and one-line failures.

The ``argparse`` types here refuse a bad value before a command starts (``argparse``
prints the option and the reason, exit 2), and :func:`failure_line` turns the errors a
command can meet while running (a zenoh session that cannot open, Ctrl-C) into one line
naming the option at fault, which ``cli.main`` prints instead of a traceback.
"""

from __future__ import annotations

import argparse
import re

#: Zenoh link protocols whose address is HOST:PORT.
_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
#: Zenoh link protocols whose address is a path or a name.
_OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
_HOST_PORT = re.compile(r"(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>[0-9]{1,5})")
#: A zenoh error's source location (`` at /root/.cargo/.../tcp.rs:61.``): noise to a user.
_SOURCE_LOCATION = re.compile(r"\s+at /\S+\.rs:\d+\.?")

EXAMPLE_ENDPOINT = "tcp/127.0.0.1:7447"
#: The exit status of a command stopped by Ctrl-C (128 + SIGINT), as shells report it.
INTERRUPTED_EXIT = 130


def endpoint(text: str) -> str:
    """A zenoh endpoint ``PROTO/ADDRESS`` (``tcp/HOST:PORT``...), optionally with zenoh's
    ``?metadata`` or ``#config`` suffix."""
    proto, sep, rest = text.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if not sep or not address:
        raise argparse.ArgumentTypeError(f"not a zenoh endpoint (PROTO/ADDRESS, e.g. {EXAMPLE_ENDPOINT}): "
                                         f"{text!r}")
    if proto in _HOST_PORT_PROTOCOLS:
        match = _HOST_PORT.fullmatch(address)
        if match is None or int(match["port"]) > 65535:
            raise argparse.ArgumentTypeError(f"not a {proto} endpoint ({proto}/HOST:PORT, port 0-65535, "
                                             f"e.g. {EXAMPLE_ENDPOINT}): {text!r}")
    elif proto not in _OTHER_PROTOCOLS:
        known = ", ".join((*_HOST_PORT_PROTOCOLS, *_OTHER_PROTOCOLS))
        raise argparse.ArgumentTypeError(f"unknown zenoh protocol {proto!r} in {text!r} (one of {known})")
    return text


def _number(text: str, kind: type[int] | type[float]) -> int | float:
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                         f"got {text!r}") from None


def positive_int(text: str) -> int:
    value = int(_number(text, int))
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    value = int(_number(text, int))
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def positive_float(text: str) -> float:
    value = float(_number(text, float))
    if not value > 0:  # also refuses nan
        raise argparse.ArgumentTypeError(f"must be greater than 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    value = float(_number(text, float))
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text}")
    return value


def unit_interval(text: str) -> float:
    """A number in [0, 1] (a score or a share)."""
    value = float(_number(text, float))
    if not 0.0 <= value <= 1.0:  # also refuses nan
        raise argparse.ArgumentTypeError(f"must be between 0 and 1, got {text}")
    return value


_BYTE_UNITS = {"": 1, "k": 1 << 10, "kib": 1 << 10, "m": 1 << 20, "mib": 1 << 20, "g": 1 << 30,
               "gib": 1 << 30}
_BYTE_SIZE = re.compile(r"([+-]?[0-9]+)\s*([A-Za-z]*)")


def byte_size(text: str) -> int:
    """A positive number of bytes: ``N``, or ``N`` with ``K``/``KiB``, ``M``/``MiB``, ``G``/``GiB``
    (powers of 1024)."""
    match = _BYTE_SIZE.fullmatch(text.strip())
    unit = _BYTE_UNITS.get(match[2].lower()) if match else None
    if match is None or unit is None:
        raise argparse.ArgumentTypeError(f"expected a byte count such as 65536, 256KiB or 64MiB, "
                                         f"got {text!r}")
    value = int(match[1]) * unit
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1 byte, got {text!r}")
    return value


def tile_grid(text: str) -> tuple[int, int]:
    """A district size in z19 tiles: ``N`` (N x N) or ``WxH``."""
    parts = text.lower().split("x")
    try:
        width, height = (int(parts[0]), int(parts[0])) if len(parts) == 1 else (int(parts[0]), int(parts[1]))
    except (ValueError, IndexError):
        raise argparse.ArgumentTypeError(f"expected N or WxH (e.g. 3 or 4x2), got {text!r}") from None
    if len(parts) > 2 or width < 1 or height < 1:
        raise argparse.ArgumentTypeError(f"expected N or WxH with counts of at least 1, got {text!r}")
    return width, height


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Help that states each option's default, unless its help already names it or there is
    none to state (a flag, a required option, an unset one)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if ("(default" in text or "default:" in text or "%(default)" in text or not action.option_strings
                or action.required
                or default is None or default is False or default is argparse.SUPPRESS or default == []):
            return text
        shown = "x".join(map(str, default)) if isinstance(default, tuple) else str(default)
        return f"{text} (default: {shown.replace('%', '%%')})".lstrip()


def failure_line(exc: BaseException, args: argparse.Namespace) -> str | None:
    """One line for an error a command met while running, naming the option at fault; None
    for an error that is not a user's (a bug: its traceback is what helps)."""
    from egcvmap_stream.transport.session import TransportError

    if isinstance(exc, KeyboardInterrupt):
        return "interrupted"
    if isinstance(exc, TransportError):
        return _transport_line(exc, args)
    return None


def _transport_line(exc: BaseException, args: argparse.Namespace) -> str:
    detail = _SOURCE_LOCATION.sub("", str(exc.__cause__ or exc)).strip()
    listen = " ".join(getattr(args, "listen", None) or [])
    connect = " ".join(getattr(args, "connect", None) or [])
    if "Address already in use" in detail:
        where = listen or "the default listen endpoint"
        return (f"--listen {where}: address already in use (another router or worker listens there? "
                "port 0 picks a free one)")
    if "Unable to connect" in detail:
        return f"--connect {connect}: no zenoh router answers there (is one running and listening on it?)"
    if listen and not connect:
        return f"--listen {listen}: cannot listen there: {detail}"
    if connect and not listen:
        return f"--connect {connect}: {detail}"
    return _SOURCE_LOCATION.sub("", str(exc))
