"""Hosts of their own on one machine: Linux network namespaces joined by a bridge.

Each "host" is a network namespace with a loopback and one veth interface, whose
other end is enslaved to a bridge living in a namespace of its own (the "switch").
Addresses come from a private /24 that exists only inside these namespaces, so the
test's traffic never touches the machine's own network. Processes are started in a
host with ``ip netns exec``: they share the file system (and /dev/shm) with every
other process, so a test that wants UDP between them must run Fast DDS with the UDP
profile (config/fastdds_udp.xml), never with shared memory.

multicast=False makes the switch drop every multicast frame (``mcast_flood off`` on
its ports, with snooping off so that no group membership lets one through): DDS's
default multicast discovery then reaches nobody, which is what many Wi-Fi and
cellular links do, and discovery must go through a discovery server or static peers.

Needs root (CAP_NET_ADMIN) and the ``ip`` tool; :func:`unavailable_reason` says why
not, for a clear skip.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass, field

__all__ = ["Fleet", "unavailable_reason"]


def _ip(*args: str, ns: str | None = None) -> None:
    argv = ["ip", *(("-n", ns) if ns else ()), *args]
    proc = subprocess.run(argv, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {proc.stderr.strip()}")


def _bridge(*args: str, ns: str) -> None:
    argv = ["ip", "netns", "exec", ns, "bridge", *args]
    proc = subprocess.run(argv, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {proc.stderr.strip()}")


def unavailable_reason() -> str | None:
    """Why network namespaces cannot be made here, or None when they can."""
    if shutil.which("ip") is None or shutil.which("bridge") is None:
        return "the `ip` and `bridge` tools (iproute2) are not installed"
    if os.geteuid() != 0:
        return "creating network namespaces needs root (CAP_NET_ADMIN)"
    name = f"amprobe{os.getpid()}"
    try:
        _ip("netns", "add", name)
    except RuntimeError as exc:
        return f"cannot create a network namespace: {exc}"
    try:
        _ip("link", "add", "br0", "type", "bridge", ns=name)
    except RuntimeError as exc:
        return f"cannot create a bridge inside a network namespace: {exc}"
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


@dataclass
class Fleet:
    """Namespaces ``<prefix>_<host>`` on the subnet 10.<a>.<b>.0/24, host k at .(k+1).

    hosts: names of the hosts (short, e.g. "server", "r0").
    multicast: the switch forwards multicast (DDS's default discovery works).
    """

    hosts: list[str]
    multicast: bool = True
    prefix: str = field(default_factory=lambda: f"am{os.getpid() % 100000}")
    addresses: dict[str, str] = field(default_factory=dict)

    @property
    def switch(self) -> str:
        return f"{self.prefix}_sw"

    def ns(self, host: str) -> str:
        return f"{self.prefix}_{host}"

    def __enter__(self) -> Fleet:
        pid = os.getpid()
        subnet = f"10.{200 + pid % 50}.{(pid // 50) % 250}"
        try:
            _ip("netns", "add", self.switch)
            _ip("link", "add", "br0", "type", "bridge", ns=self.switch)
            # Flood multicast to every port: with snooping and no IGMP querier the bridge
            # could keep DDS's discovery multicast from hosts that joined the group.
            _ip("link", "set", "br0", "type", "bridge", "mcast_snooping", "0", ns=self.switch)
            _ip("link", "set", "br0", "up", ns=self.switch)
            for k, host in enumerate(self.hosts):
                ns, port = self.ns(host), f"p{k}"
                _ip("netns", "add", ns)
                _ip("link", "add", port, "netns", self.switch, "type", "veth", "peer", "name", "eth0", "netns", ns)
                _ip("link", "set", port, "master", "br0", ns=self.switch)
                _ip("link", "set", port, "up", ns=self.switch)
                if not self.multicast:
                    _bridge("link", "set", "dev", port, "mcast_flood", "off", ns=self.switch)
                address = f"{subnet}.{k + 1}"
                _ip("addr", "add", f"{address}/24", "dev", "eth0", ns=ns)
                _ip("link", "set", "eth0", "up", ns=ns)
                _ip("link", "set", "lo", "up", ns=ns)
                self.addresses[host] = address
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        for ns in [self.ns(h) for h in self.hosts] + [self.switch]:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)

    def exec_prefix(self, host: str) -> list[str]:
        """argv prefix that runs a command on ``host``."""
        return ["ip", "netns", "exec", self.ns(host)]

    def bytes_received(self, host: str) -> int:
        """Bytes the host's network interface received (over the bridge, not loopback)."""
        out = subprocess.run(["ip", "netns", "exec", self.ns(host), "cat", "/sys/class/net/eth0/statistics/rx_bytes"],
                             capture_output=True, text=True, check=True)
        return int(out.stdout.strip())
