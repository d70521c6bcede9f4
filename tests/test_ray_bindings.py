"""A local Ray instance (`ray_session` without an address) is for this machine alone: it
serves no dashboard, and none of its processes listens on an address other machines reach.

Whoever reaches a Ray port can run code in its workers, so this is checked on the running
processes themselves: every descendant of the test process, its listening TCP sockets read
from /proc (the kernel's view, whatever Ray's own settings say).
"""

from __future__ import annotations

import ipaddress
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import ray

from gsctl.core.cluster import ray_session

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(sys.platform != "linux", reason="reads sockets and processes in /proc"),
]

PROC = Path("/proc")
LISTEN = "0A"
"""The TCP state LISTEN in /proc/net/tcp."""
DASHBOARD_SCRIPT = "dashboard/dashboard.py"
"""What the command line of Ray's dashboard process runs."""
DASHBOARD_PORT = 8265
"""The dashboard's default port."""
SETTLE_S = 1.0
"""Seconds between two looks at the listeners; they are taken when two looks agree."""
SETTLE_TIMEOUT_S = 30.0


@dataclass(frozen=True)
class Listener:
    """A listening TCP socket and the process holding it."""

    pid: int
    command: str
    address: ipaddress.IPv4Address | ipaddress.IPv6Address
    port: int

    def is_loopback(self) -> bool:
        """Only this machine can connect (127.0.0.0/8, ::1, or IPv4 loopback mapped in IPv6)."""
        mapped = getattr(self.address, "ipv4_mapped", None)  # ::ffff:127.0.0.1
        return self.address.is_loopback or (mapped is not None and mapped.is_loopback)

    def __str__(self) -> str:
        return f"{self.address}:{self.port} (pid {self.pid}: {self.command[:120]})"


def _address(hex_address: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    """An address of /proc/net/tcp{,6}: 32-bit words in the host's byte order."""
    raw = bytes.fromhex(hex_address)
    if sys.byteorder == "little":
        raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
    return ipaddress.ip_address(raw)


def listening_sockets() -> dict[str, tuple[ipaddress.IPv4Address | ipaddress.IPv6Address, int]]:
    """Socket inode -> (address, port) of every listening TCP socket in this namespace."""
    found = {}
    for table in ("tcp", "tcp6"):
        path = PROC / "net" / table
        if not path.exists():  # no IPv6 in this kernel
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if state == LISTEN:
                hex_address, _, hex_port = local.partition(":")
                found[inode] = (_address(hex_address), int(hex_port, 16))
    return found


def descendants(root: int) -> set[int]:
    """`root` and every process below it."""
    children: dict[int, list[int]] = {}
    for entry in PROC.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:  # gone meanwhile
            continue
        # The command name, in parentheses, may hold spaces: the parent follows its ")".
        parent = int(stat.rpartition(")")[2].split()[1])
        children.setdefault(parent, []).append(int(entry.name))
    found, todo = set(), [root]
    while todo:
        pid = todo.pop()
        found.add(pid)
        todo += children.get(pid, [])
    return found


def socket_inodes(pid: int) -> set[str]:
    """The inodes of the sockets `pid` holds open."""
    inodes = set()
    try:
        for fd in (PROC / str(pid) / "fd").iterdir():
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[len("socket:[") : -1])
    except OSError:  # gone meanwhile
        pass
    return inodes


def command_line(pid: int) -> str:
    """`pid`'s command line, "" once it is gone."""
    try:
        return (PROC / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
    except OSError:
        return ""


def listeners_below(root: int) -> tuple[set[int], set[Listener]]:
    """The processes from `root` down, and their listening TCP sockets."""
    sockets = listening_sockets()
    pids = descendants(root)
    found = set()
    for pid in pids:
        for inode in socket_inodes(pid) & sockets.keys():
            address, port = sockets[inode]
            found.add(Listener(pid, command_line(pid), address, port))
    return pids, found


def settled_listeners(root: int) -> tuple[set[int], set[Listener]]:
    """`listeners_below` once two looks `SETTLE_S` apart agree (Ray's agents start late)."""
    pids, found = listeners_below(root)
    deadline = time.monotonic() + SETTLE_TIMEOUT_S
    while time.monotonic() < deadline:
        time.sleep(SETTLE_S)
        again = listeners_below(root)
        if again[1] == found:
            break
        pids, found = again
    return pids, found


def test_a_local_session_serves_no_dashboard_and_listens_on_loopback_only() -> None:
    assert not ray.is_initialized(), "another Ray session is open in this process"
    with ray_session(None, 2):
        # A task makes a worker start and listen, so that the look below sees one.
        worker = ray.get(ray.remote(num_cpus=1)(lambda: os.getpid()).remote())
        pids, listeners = settled_listeners(os.getpid())
    assert not ray.is_initialized()
    assert worker in pids, "the scan does not see Ray's workers"
    assert listeners, "the scan found no listening socket at all"
    exposed = sorted(str(item) for item in listeners if not item.is_loopback())
    assert not exposed, "Ray listens beyond the loopback address:\n" + "\n".join(exposed)
    dashboard = sorted(
        str(item)
        for item in listeners
        if DASHBOARD_SCRIPT in item.command or item.port == DASHBOARD_PORT
    )
    assert not dashboard, "Ray's dashboard serves:\n" + "\n".join(dashboard)
