"""Helpers to check the loopback-only rule on processes the tests started."""

import ipaddress

import psutil


def listening_addresses(pids):
    """(pid, ip, port) of every listening TCP socket and bound UDP socket of the given processes."""
    found = []
    for pid in pids:
        try:
            conns = psutil.Process(pid).net_connections(kind="inet")
        except psutil.NoSuchProcess:
            continue
        for c in conns:
            # SOCK_DGRAM (type 2) has no LISTEN state: a bound UDP socket counts.
            if (c.status == psutil.CONN_LISTEN or c.type == 2) and c.laddr:
                found.append((pid, c.laddr.ip, c.laddr.port))
    return found


def non_loopback(addresses):
    return [a for a in addresses if not ipaddress.ip_address(a[1]).is_loopback]


def igmp_groups() -> set[str]:
    """Multicast groups joined on any interface, from /proc/net/igmp (and igmp6)."""
    groups = set()
    for path in ("/proc/net/igmp", "/proc/net/igmp6"):
        try:
            with open(path) as fh:
                for line in fh:
                    parts = line.split()
                    if path.endswith("igmp") and len(parts) >= 1 and len(parts[0]) == 8 and parts[0] != "Idx":
                        groups.add(parts[0])
                    elif path.endswith("igmp6") and len(parts) >= 3:
                        groups.add(parts[2])
        except FileNotFoundError:
            continue
    return groups
