"""Nobody in who does not belong (issue 5): every listener on 127.0.0.1 unless told.

- the defaults: the page (``wecs-dashboard``, ``wecs-demo``, ``wecs-soak``) on
  ``127.0.0.1``, the demo's zenoh router on ``tcp/127.0.0.1:7447``, every other zenoh
  config (``make_config``: service, simulator, dashboard) listening on nothing;
- another address needs the flag (``--host``, ``--zenoh-listen``, a ``--zenoh-config``
  file) and is logged as a WARNING naming the address (checked on the functions the tools
  call; no socket is opened on such an address);
- the real thing: ``wecs-demo`` on free ports; every TCP socket in LISTEN and every bound
  UDP socket of the demo and of its children (CAN server, service, vehicle, dashboard),
  read from ``/proc``, is on loopback,
  and the two expected listeners (page, router) are among them. About 10 s.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dashboard.cli import build_parser as dashboard_parser
from dashboard.cli import warn_if_exposed_host
from dashboard.demo import build_parser as demo_parser
from dashboard.launcher import free_port
from wecs_experiments.soak import build_parser as soak_parser
from wecs_service.telemetry.zconfig import endpoint_host, make_config, warn_if_exposed

EXAMPLE = "192.0.2.10"
"""An address of TEST-NET-1 (RFC 5737): named in configs only, never bound or reached."""




def test_defaults_are_loopback_or_nothing() -> None:
    """Pages on 127.0.0.1; the demo's router on loopback; other zenoh configs listen on
    nothing (clients of tcp/127.0.0.1:7447)."""
    assert dashboard_parser().parse_args([]).host == "127.0.0.1"
    demo = demo_parser().parse_args([])
    assert demo.host == "127.0.0.1" and demo.zenoh_listen == "tcp/127.0.0.1:7447"
    soak = soak_parser().parse_args([])
    assert soak.host == "127.0.0.1" and soak.zenoh_listen == "tcp/127.0.0.1:7447"
    conf = make_config()
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("mode")) == "client"


def test_endpoint_host() -> None:
    """Host of an endpoint, without zenoh's suffixes; None for a unix socket."""
    assert endpoint_host("tcp/127.0.0.1:7447") == "127.0.0.1"
    assert endpoint_host("tcp/[::1]:7447") == "::1"
    assert endpoint_host("udp/192.0.2.10:7447#iface=eth0") == EXAMPLE
    assert endpoint_host("tcp/localhost:7447?so_sndbuf=1") == "localhost"
    assert endpoint_host("unixsock-stream//tmp/z.sock") is None


def test_non_loopback_zenoh_listen_is_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    """``--zenoh-listen tcp/192.0.2.10:7447``: the config is built, a WARNING names it."""
    with caplog.at_level(logging.WARNING):
        conf = make_config([], [f"tcp/{EXAMPLE}:7447"])
    assert json.loads(conf.get_json("listen/endpoints")) == [f"tcp/{EXAMPLE}:7447"]
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and EXAMPLE in warnings[0].getMessage()
    assert "not loopback" in warnings[0].getMessage()
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        make_config([], ["tcp/127.0.0.1:7447", "tcp/[::1]:7448", "tcp/localhost:7449",
                         "unixsock-stream//tmp/wecs-z.sock"])
        make_config([f"tcp/{EXAMPLE}:7447"], [])  # connecting out listens on nothing
    assert caplog.records == []
    assert warn_if_exposed(["tcp/127.0.0.2:1", f"tcp/{EXAMPLE}:2"]) == [f"tcp/{EXAMPLE}:2"]


def test_non_loopback_zenoh_listen_from_a_config_file_is_a_warning(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A ``--zenoh-config`` file's listen endpoint is warned about the same way."""
    path = tmp_path / "z.json5"
    path.write_text(json.dumps({"mode": "router",
                                "listen": {"endpoints": [f"tcp/{EXAMPLE}:7447"]}}))
    with caplog.at_level(logging.WARNING):
        make_config([], [], str(path))
    assert [r.levelno for r in caplog.records] == [logging.WARNING]
    assert EXAMPLE in caplog.records[0].getMessage()


def test_non_loopback_page_is_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    """``--host 192.0.2.10``: a WARNING naming the address; loopback names: none."""
    with caplog.at_level(logging.WARNING):
        assert warn_if_exposed_host(EXAMPLE) is True
    assert len(caplog.records) == 1 and EXAMPLE in caplog.records[0].getMessage()
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        for host in ("127.0.0.1", "::1", "localhost", "127.1.2.3"):
            assert warn_if_exposed_host(host) is False
    assert caplog.records == []


def _hex_address(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    """``/proc/net/tcp``'s ``ADDR`` of ``ADDR:PORT`` (little-endian 32-bit words)."""
    raw = bytes.fromhex(text)
    words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    return ipaddress.ip_address(words)


def listeners(pid: int) -> list[tuple[str, str, int]]:
    """(protocol, address, port) of the TCP sockets in LISTEN and the bound UDP sockets of
    process ``pid``, from ``/proc/<pid>/fd`` and ``/proc/<pid>/net``."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        lines = Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]
        for line in lines:
            cols = line.split()
            local, state, inode = cols[1], cols[3], cols[9]
            if inode not in inodes:
                continue
            addr, port = local.split(":")
            if proto.startswith("tcp") and state != "0A":  # 0A = LISTEN
                continue
            found.append((proto, str(_hex_address(addr)), int(port, 16)))
    return found


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def test_demo_listens_on_loopback_only(tmp_path: Path) -> None:
    """``wecs-demo`` with its defaults but free ports: all its listeners on loopback."""
    web, zport = free_port(), free_port()
    proc = subprocess.Popen([sys.executable, "-m", "dashboard.demo", "--port", str(web),
                             "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--duration", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 45
        lines: list[str] = []
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if "scenario curve" in line or not line:
                break
        assert "scenario curve" in lines[-1], "".join(lines)
        found = {pid: listeners(pid) for pid in [proc.pid, *_children(proc.pid)]}
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    # the demo, the CAN server (python-can-remote where there is no vcan0), the service,
    # the vehicle and the dashboard
    assert len(found) == (4 if Path("/sys/class/net/vcan0").exists() else 5), found
    every = [item for items in found.values() for item in items]
    assert ("tcp", "127.0.0.1", zport) in found[proc.pid], found
    assert any(port == web for _, _, port in every), found
    exposed = [item for item in every if not ipaddress.ip_address(item[1]).is_loopback]
    assert exposed == [], found
