"""The zenoh configuration every WECS tool uses: :func:`make_config`, :func:`add_zenoh_args`.

Roles (one rule for all tools, so ``wecs-demo`` can start one hub and connect the rest):

- **client** (the default): listens on nothing, connects to ``--zenoh-connect`` endpoints,
  by default :data:`DEFAULT_ENDPOINT` (``tcp/127.0.0.1:7447``). A client's traffic goes
  through the process it connects to.
- **router** (the hub): chosen when ``--zenoh-listen`` endpoints are given. It routes
  between all clients connected to it, and may itself connect onward (``--zenoh-connect``)
  to another router, e.g. a fleet router. Exactly one process of a deployment listens;
  ``wecs-demo`` makes it ``--zenoh-listen tcp/127.0.0.1:7447`` and everything else
  connects with the defaults.

(Measured with zenoh 1.10 here: clients connected to a router or peer hub exchange
publications, queries and liveliness; *peers* connected to a hub with gossip off do not.)

Network rules, enforced whatever the source (a ``--zenoh-config`` JSON5 file included):

- ``scouting/multicast/enabled = false`` and ``scouting/gossip/enabled = false``: no
  multicast ever, no discovery; every link is an explicit endpoint;
- ``listen/endpoints`` and ``connect/endpoints`` are always set explicitly (a config file's
  endpoints are kept unless a flag gives others); a wildcard address (``0.0.0.0``, ``[::]``)
  is refused — zenoh's own default for a peer would listen on all interfaces;
- nothing listens unless ``--zenoh-listen`` (or a config file) says so; a listen endpoint
  that is not on loopback (``127.0.0.0/8``, ``::1``, ``localhost``; or a unix socket) is
  logged as a WARNING naming the address, since other machines can reach it;
- ``transport/shared_memory/enabled = false``: zenoh's default maps a 16 MiB
  shared-memory pool per process (``/dev/shm/*.zenoh``) the first time a sample exceeds
  3 KiB — a telemetry batch does — which showed as a 16–17 MB step of resident memory at a
  random moment of a soak run; every sample goes through the loopback link instead;
- a ``mode`` set in the file is kept (``client``/``router``; ``peer`` only with a listen
  endpoint), otherwise the role follows the rule above.

A client's ``zenoh.open`` fails at once when no endpoint answers (zenoh's client default:
connect timeout 0, exit on failure); the publishers retry in the background. Once open, a
client reconnects by itself when its router comes back.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
from collections.abc import Iterable, Sequence
from typing import Final

import zenoh

from wecs_service.errors import WecsError

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT: Final = "tcp/127.0.0.1:7447"
"""Where a client connects when no ``--zenoh-connect`` is given (the demo's hub)."""
_WILDCARDS: Final = ("0.0.0.0", "[::]", "::", "[0:0:0:0:0:0:0:0]")


class ZenohConfigError(WecsError, ValueError):
    """An invalid zenoh setting (one line naming the setting)."""


def split_endpoints(values: Iterable[str] | str | None) -> list[str]:
    """Endpoints from repeated and/or comma-separated values (empty items dropped)."""
    if values is None:
        return []
    if isinstance(values, str):
        values = [values]
    return [item.strip() for value in values for item in value.split(",") if item.strip()]


def check_endpoint(endpoint: str) -> None:
    """Raise :class:`ZenohConfigError` unless ``endpoint`` is ``proto/address`` without a
    wildcard host (``tcp/127.0.0.1:7447``, ``tcp/[::1]:7447``, ``unix/...``)."""
    proto, sep, address = endpoint.partition("/")
    if not sep or not proto or not address:
        raise ZenohConfigError(f"endpoint {endpoint!r} is not <proto>/<address>")
    host = address.rsplit(":", 1)[0] if proto not in ("unixsock-stream", "unix") else address
    if host in _WILDCARDS or host.strip("[]") in ("", "::"):
        raise ZenohConfigError(f"endpoint {endpoint!r}: wildcard addresses are not allowed; "
                               "give an explicit interface address (e.g. 127.0.0.1)")


def endpoint_host(endpoint: str) -> str | None:
    """The host part of ``endpoint`` (``tcp/[::1]:7447`` → ``::1``); None for a unix socket.

    Zenoh's ``#metadata`` and ``?config`` suffixes are left out.
    """
    proto, _, address = endpoint.partition("/")
    if proto in ("unixsock-stream", "unix"):
        return None
    address = address.split("#", 1)[0].split("?", 1)[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return host.strip("[]")


def is_loopback_host(host: str) -> bool:
    """True if ``host`` names the loopback interface only (``127.0.0.0/8``, ``::1``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def warn_if_exposed(endpoints: Iterable[str], what: str = "zenoh listens on") -> list[str]:
    """Log a WARNING for each listen endpoint reachable from other machines; return them."""
    exposed = []
    for endpoint in endpoints:
        host = endpoint_host(endpoint)
        if host is not None and not is_loopback_host(host):
            log.warning("%s %s (address %s): not loopback, reachable from other machines",
                        what, endpoint, host)
            exposed.append(endpoint)
    return exposed


def _file_endpoints(conf: zenoh.Config, which: str) -> list[str] | None:
    """The ``which/endpoints`` list a config file set, or None if it left zenoh's default."""
    value = json.loads(conf.get_json(f"{which}/endpoints"))
    return [str(e) for e in value] if isinstance(value, list) else None


def make_config(connect: Sequence[str] = (), listen: Sequence[str] = (),
                config_file: str | None = None) -> zenoh.Config:
    """A zenoh config following the rules of this module.

    ``connect``/``listen``: endpoints (empty: from ``config_file``, else the defaults:
    a client of :data:`DEFAULT_ENDPOINT`). ``config_file``: a zenoh JSON5 config read
    first. Raises :class:`ZenohConfigError` for a bad endpoint, a wildcard listen or an
    unreadable file.
    """
    if config_file is not None:
        try:
            conf = zenoh.Config.from_file(config_file)
        except Exception as exc:  # noqa: BLE001 - zenoh raises its own ZError
            raise ZenohConfigError(f"--zenoh-config {config_file}: {exc}") from exc
    else:
        conf = zenoh.Config()
    listen_eps = split_endpoints(listen) or _file_endpoints(conf, "listen") or []
    connect_eps = split_endpoints(connect) or _file_endpoints(conf, "connect") or []
    mode = json.loads(conf.get_json("mode"))
    if mode is None:
        mode = "router" if listen_eps else "client"
    if mode not in ("client", "router", "peer"):
        raise ZenohConfigError(f"zenoh mode {mode!r} is not client, peer or router")
    if mode == "client":
        if listen_eps:
            raise ZenohConfigError("a zenoh client cannot listen; drop mode=client or "
                                   "the listen endpoints")
        connect_eps = connect_eps or [DEFAULT_ENDPOINT]
    elif not listen_eps:
        raise ZenohConfigError(f"zenoh mode {mode!r} needs an explicit listen endpoint "
                               "(--zenoh-listen tcp/127.0.0.1:PORT)")
    for endpoint in listen_eps + connect_eps:
        check_endpoint(endpoint)
    warn_if_exposed(listen_eps)
    for name, value in (("mode", mode), ("listen/endpoints", listen_eps),
                        ("connect/endpoints", connect_eps),
                        ("scouting/multicast/enabled", False),
                        ("scouting/gossip/enabled", False),
                        ("transport/shared_memory/enabled", False)):
        conf.insert_json5(name, json.dumps(value))
    return conf


def describe(conf: zenoh.Config) -> str:
    """One line for logs: mode and endpoints of ``conf``."""
    mode = json.loads(conf.get_json("mode"))
    listen = json.loads(conf.get_json("listen/endpoints"))
    connect = json.loads(conf.get_json("connect/endpoints"))
    return f"zenoh {mode}, listen {listen or '-'}, connect {connect or '-'}"


def add_zenoh_args(parser: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    """Add ``--zenoh-connect``, ``--zenoh-listen`` and ``--zenoh-config FILE`` (group)."""
    group = parser.add_argument_group(
        "zenoh (default: client of tcp/127.0.0.1:7447; listening makes this process the "
        "router others connect to; never multicast)")
    group.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                       help="connect to ENDPOINT (repeatable or comma-separated), "
                       f"default {DEFAULT_ENDPOINT}")
    group.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT",
                       help="listen on ENDPOINT, e.g. tcp/127.0.0.1:7447 (this process "
                       "becomes a router)")
    group.add_argument("--zenoh-config", metavar="FILE",
                       help="zenoh JSON5 config file (flags override its endpoints; "
                       "scouting is always off)")
    return group


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """:func:`make_config` from the flags of :func:`add_zenoh_args`."""
    return make_config(split_endpoints(args.zenoh_connect), split_endpoints(args.zenoh_listen),
                       args.zenoh_config)
