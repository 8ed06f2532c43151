"""The test fleet's switch (test/ros/netns.py): multicast crosses it only when asked to.

test_across_hosts relies on this: its discovery-server run must not find its peers by
DDS's multicast discovery behind the test's back.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from ros import netns

GROUP, PORT = "239.255.0.1", 7400  # DDS's discovery group and domain 0's port

RECEIVE = f"""
import socket, struct, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("", {PORT}))
s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, struct.pack("4s4s", socket.inet_aton("{GROUP}"),
             socket.inet_aton(sys.argv[1])))
s.settimeout(3.0)
try:
    print(s.recv(100).decode())
except socket.timeout:
    print("nothing")
"""

SEND = f"""
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(sys.argv[1]))
for _ in range(20):
    s.sendto(b"hello", ("{GROUP}", {PORT}))
    time.sleep(0.1)
"""


@pytest.mark.parametrize("multicast", [True, False])
def test_switch_forwards_multicast_only_when_asked(multicast: bool) -> None:
    reason = netns.unavailable_reason()
    if reason is not None:
        pytest.skip(f"network namespaces cannot be made on this machine: {reason}")
    with netns.Fleet(["a", "b"], multicast=multicast) as fleet:
        rx = subprocess.Popen([*fleet.exec_prefix("b"), sys.executable, "-c", RECEIVE, fleet.addresses["b"]],
                              stdout=subprocess.PIPE, text=True)
        subprocess.run([*fleet.exec_prefix("a"), sys.executable, "-c", SEND, fleet.addresses["a"]], check=True,
                       timeout=30)
        got = rx.communicate(timeout=30)[0].strip()
    assert got == ("hello" if multicast else "nothing")
