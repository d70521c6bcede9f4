"""Ray for the duration of a command: a local instance, or a running cluster.

Training with actors, parallel evaluation and parallel compare runs all open their Ray
session here, so a local instance is set up one way everywhere.
"""

from __future__ import annotations

import logging
import signal
import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import ray
from ray._private import ray_constants

from gsctl.core.errors import GsctlError


class ClusterError(GsctlError):
    """The Ray cluster cannot be reached or started."""


PROBE_TIMEOUT_S = 5.0
"""How long to try a TCP connection to a cluster's HOST:PORT before giving up, seconds."""


def _probe(address: str) -> None:
    """Fail fast on a HOST:PORT nobody listens on (Ray itself retries for minutes)."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise ClusterError(f"--address: expected auto or HOST:PORT, got {address!r}")
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), PROBE_TIMEOUT_S).close()
    except OSError as exc:
        raise ClusterError(f"cannot reach the Ray cluster at {address} ({exc})") from None


NODE_ID_DIGITS = 12
"""Hex digits of a Ray node id that name the node in episode rows."""


def node_id() -> str:
    """The Ray node this process runs on (the first NODE_ID_DIGITS hex digits of its id),
    or "" when it is not part of a Ray session."""
    if not ray.is_initialized():
        return ""
    return ray.get_runtime_context().get_node_id()[:NODE_ID_DIGITS]


@contextmanager
def ray_session(address: str | None, cpus: int) -> Iterator[None]:
    """Ray for the duration of a command: a local instance with `cpus` CPUs (stopped on
    exit), or the running cluster at `address` ("auto", or HOST:PORT of its head node).
    Inside a session already open, nothing changes.

    A local instance is for this machine alone: its processes listen on the loopback
    address only, and it starts no dashboard web server (whoever reaches Ray's ports can
    run code in its workers, unless its token authentication is on).

    Raises:
        ClusterError: the cluster at `address` cannot be reached.
    """
    if ray.is_initialized():
        yield
        return
    if address not in (None, "auto"):
        _probe(address)
    # Ray puts a crash handler of its own on SIGTERM; the command's handler (a `kill` stops
    # training as Ctrl-C does) goes back in place once Ray has started.
    on_term = signal.getsignal(signal.SIGTERM)
    try:
        if address is None:
            # Ray on Linux swaps a loopback node address for the machine's reachable one,
            # and its servers then listen on every interface. With its cluster switch off
            # (what RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 sets, read at import) the node keeps
            # 127.0.0.1 and they listen there alone; it matters only while the node starts.
            clusters = getattr(ray_constants, "ENABLE_RAY_CLUSTER", True)
            ray_constants.ENABLE_RAY_CLUSTER = False
            try:
                ray.init(
                    num_cpus=cpus,
                    include_dashboard=False,
                    dashboard_host="127.0.0.1",
                    logging_level=logging.ERROR,
                    log_to_driver=False,
                    _node_ip_address="127.0.0.1",
                )
            finally:
                ray_constants.ENABLE_RAY_CLUSTER = clusters
        else:
            ray.init(address=address, logging_level=logging.ERROR, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = address or "this machine"
        raise ClusterError(f"cannot reach the Ray cluster at {where} ({exc})") from None
    if callable(on_term) and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        ray.shutdown()
