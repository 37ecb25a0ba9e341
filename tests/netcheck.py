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


# --- per-process sockets, read from the process's own network namespace ---------------------------------------
# psutil reads /proc/net/* of the *caller's* namespace, so it misses the sockets of a process in another network
# namespace; /proc/<pid>/net/* is the namespace of <pid>, and /proc/<pid>/fd names the socket inodes it holds.

_TCP_STATES = {"01": "ESTABLISHED", "02": "SYN_SENT", "03": "SYN_RECV", "04": "FIN_WAIT1", "05": "FIN_WAIT2",
               "06": "TIME_WAIT", "07": "CLOSE", "08": "CLOSE_WAIT", "09": "LAST_ACK", "0A": "LISTEN",
               "0B": "CLOSING"}


def _hex_addr(text: str, v6: bool) -> tuple[str, int]:
    import socket
    import struct

    host, port = text.split(":")
    raw = bytes.fromhex(host)
    if v6:
        raw = b"".join(struct.pack("<I", struct.unpack(">I", raw[i:i + 4])[0]) for i in range(0, 16, 4))
        ip = socket.inet_ntop(socket.AF_INET6, raw)
    else:
        ip = socket.inet_ntop(socket.AF_INET, struct.pack("<I", int(host, 16)))
    return ip, int(port, 16)


def proc_sockets(pid: int) -> list[dict]:
    """Every inet socket ``pid`` holds: proto (tcp/udp), laddr, raddr, state (TCP) — in its own namespace."""
    import os

    try:
        inodes = set()
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return []
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            with open(f"/proc/{pid}/net/{proto}") as fh:
                lines = fh.readlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) < 10 or parts[9] not in inodes:
                continue
            v6 = proto.endswith("6")
            out.append({"pid": pid, "proto": proto.rstrip("6"), "laddr": _hex_addr(parts[1], v6),
                        "raddr": _hex_addr(parts[2], v6),
                        "state": _TCP_STATES.get(parts[3], parts[3]) if proto.startswith("tcp") else "UDP"})
    return out


def tree_pids(pid: int) -> list[int]:
    """``pid`` and all its descendants now."""
    try:
        p = psutil.Process(pid)
        return [pid, *(c.pid for c in p.children(recursive=True))]
    except psutil.NoSuchProcess:
        return []


def parse_igmp(igmp: str, igmp6: str = "") -> set[str]:
    """``device:group`` of every membership in /proc/net/igmp and /proc/net/igmp6 texts."""
    groups = set()
    dev = "?"
    for line in igmp.splitlines():
        parts = line.split()
        if not parts or parts[0] == "Idx":
            continue
        if not line[0].isspace():
            dev = parts[1].rstrip(":")
        elif len(parts[0]) == 8:
            groups.add(f"{dev}:{parts[0]}")
    for line in igmp6.splitlines():
        parts = line.split()
        if len(parts) >= 3:
            groups.add(f"{parts[1]}:{parts[2]}")
    return groups


def ns_igmp_groups(pid: int) -> set[str]:
    """Multicast groups joined in ``pid``'s network namespace (/proc/<pid>/net/igmp and igmp6)."""
    texts = []
    for name in ("igmp", "igmp6"):
        try:
            with open(f"/proc/{pid}/net/{name}") as fh:
                texts.append(fh.read())
        except OSError:
            texts.append("")
    return parse_igmp(*texts)


def netns_igmp_groups(ns: str) -> set[str]:
    """The same for a named namespace (``ip netns exec NS cat ...``)."""
    import subprocess

    texts = [subprocess.run(["ip", "netns", "exec", ns, "cat", f"/proc/net/{name}"], capture_output=True, text=True,
                            timeout=20).stdout for name in ("igmp", "igmp6")]
    return parse_igmp(*texts)


def unspecified_or_outside(sock: dict, allowed) -> bool:
    """True when a socket's local or remote address is neither loopback nor in the ``allowed`` networks."""
    ok = [ipaddress.ip_network(n) for n in allowed]
    for ip, port in (sock["laddr"], sock["raddr"]):
        a = ipaddress.ip_address(ip)
        if a.is_unspecified:
            if ip == sock["raddr"][0] and port == 0:
                continue  # a listening or unconnected socket has no peer
            return True
        if a.is_loopback or any(a in n for n in ok):
            continue
        return True
    return False
