"""Which camera URLs the service may open: the source policy (issue 22).

A request names camera sources; without a policy a camera URL turns the service into a
proxy (loopback, the cloud metadata address, the service's own port). So a URL is opened
only when an operator allows it (``DCHM_STREAM_ALLOW``, :class:`SourcePolicy`):

* the text is a plain URL: printable ASCII, no space, no control character, no
  percent-encoded CR / LF / NUL (nothing can forge a protocol line), no user-info
  (``user:pass@``), a scheme of :data:`URL_SCHEMES`, a host, a port in 1..65535;
* HLS playlists (``.m3u8`` / ``.m3u``), which make FFmpeg fetch further URLs from hosts
  the playlist names, only with ``allow_hls``;
* the host is resolved (``socket.getaddrinfo``: decimal, octal and hex IPv4 forms become
  the address they mean) and *every* address must lie in an allowed network (IPv4-mapped
  IPv6 counts as its IPv4 address), unless the host is itself an allowed name;
* the source is then opened at the address that was checked (:attr:`Checked.url`), so a
  DNS answer that changes between the check and the connection is not followed; the
  check runs again on every reconnect.

Nothing is allowed by default: every URL source is refused with the allow list named.
"""

from __future__ import annotations

import ipaddress
import re
import socket
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from urllib.parse import urlsplit

from .errors import ServiceInputError

__all__ = ["URL_SCHEMES", "SourceRefused", "Checked", "SourcePolicy", "parse_url",
           "is_hls", "Resolver"]

#: Schemes a camera URL may have.
URL_SCHEMES = ("rtsp", "rtsps", "http", "https")
DEFAULT_PORTS = {"rtsp": 554, "rtsps": 322, "http": 80, "https": 443}
#: Printable ASCII without space: what a URL may hold (RFC 3986 characters and '%').
_PLAIN = re.compile(r"^[\x21-\x7e]+$")
#: Percent-encoded bytes a protocol line must never get: NUL, LF, CR.
_ENCODED_CONTROL = re.compile(r"%(0[0-9a-f]|1[0-9a-f]|7f)", re.IGNORECASE)
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?"
                       r"(\.[a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?)*\.?$")

#: ``resolver(host, port)`` -> the addresses the host stands for (tests replace it).
Resolver = Callable[[str, int], Sequence[str]]
Address = ipaddress.IPv4Address | ipaddress.IPv6Address
Network = ipaddress.IPv4Network | ipaddress.IPv6Network


class SourceRefused(ServiceInputError):
    """A source the policy does not allow (answered 422; a reconnect refused the same)."""


@dataclass(frozen=True)
class ParsedURL:
    """scheme (lower case), host (lower case, no brackets), port, target (path + query)."""

    scheme: str
    host: str
    port: int
    target: str


@dataclass(frozen=True)
class Checked:
    """A URL that passed the policy: ``url`` is the same URL with the host replaced by
    ``address``, the address that was checked (what is then opened)."""

    original: str
    parsed: ParsedURL
    address: str

    @property
    def url(self) -> str:
        host = f"[{self.address}]" if ":" in self.address else self.address
        return f"{self.parsed.scheme}://{host}:{self.parsed.port}{self.parsed.target}"


def is_hls(target: str) -> bool:
    """Whether a URL's path names an HLS playlist (FFmpeg then fetches what it lists)."""
    path = target.split("?", 1)[0].lower()
    return path.endswith((".m3u8", ".m3u"))


def parse_url(url: str) -> ParsedURL:
    """Check the text of a camera URL (no network); raises :class:`SourceRefused`."""
    if not isinstance(url, str) or not _PLAIN.match(url):
        raise SourceRefused("URL must be printable ASCII without spaces or control "
                            "characters (percent-encode them)")
    if _ENCODED_CONTROL.search(url):
        raise SourceRefused("URL holds a percent-encoded control character (%00-%1F, %7F)")
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise SourceRefused(f"not a URL ({exc})") from None
    scheme = parts.scheme.lower()
    if scheme not in URL_SCHEMES:
        raise SourceRefused(f"scheme {scheme!r} not allowed; use one of {list(URL_SCHEMES)}")
    if "@" in parts.netloc:
        raise SourceRefused("URL has user-info (user:password@); credentials in a URL are "
                            "refused")
    host = (parts.hostname or "").lower()
    if not host:
        raise SourceRefused("URL has no host")
    if port == 0:
        raise SourceRefused("URL port 0")
    target = parts.path or "/"
    if parts.query:
        target += "?" + parts.query
    return ParsedURL(scheme, host, port or DEFAULT_PORTS[scheme], target)


def _address(text: str) -> Address:
    a = ipaddress.ip_address(text.split("%", 1)[0])  # a scope id is not part of it
    if isinstance(a, ipaddress.IPv6Address) and a.ipv4_mapped is not None:
        return a.ipv4_mapped
    return a


def system_resolver(host: str, port: int) -> list[str]:
    """Every address ``getaddrinfo`` gives for ``host`` (TCP), in its order."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return list(dict.fromkeys(str(info[4][0]) for info in infos))


class SourcePolicy:
    """The operator's allow list: networks (``10.0.0.0/24``, ``192.0.2.7``, ``fd00::/8``)
    and host names (``cam1.site.lan``: that name, whatever it resolves to).

    ``allow_hls``: HLS playlists allowed (FFmpeg follows the playlist's URLs to the hosts
    it names; only for trusted sources). ``resolver``: how hosts are resolved.
    """

    def __init__(self, allow: Iterable[str] = (), *, allow_hls: bool = False,
                 resolver: Resolver | None = None) -> None:
        self.networks: list[Network] = []
        self.names: set[str] = set()
        for raw in allow:
            entry = raw.strip().lower()
            if not entry:
                continue
            try:
                net = ipaddress.ip_network(entry, strict=False)
            except ValueError:
                if not _HOSTNAME.match(entry) or entry.replace(".", "").isdigit():
                    raise ValueError(f"stream allow list: {raw!r} is neither a network "
                                     "(CIDR or address) nor a host name") from None
                self.names.add(entry.rstrip("."))
                continue
            if isinstance(net, ipaddress.IPv6Network) and net.network_address.ipv4_mapped:
                mapped = net.network_address.ipv4_mapped
                net = ipaddress.ip_network(f"{mapped}/{max(0, net.prefixlen - 96)}")
            self.networks.append(net)
        self.allow_hls = bool(allow_hls)
        self.resolver: Resolver = resolver or system_resolver

    @classmethod
    def from_text(cls, text: str, **kw: object) -> SourcePolicy:
        """From ``DCHM_STREAM_ALLOW``: entries separated by commas or spaces."""
        return cls(re.split(r"[\s,]+", text or ""), **kw)  # type: ignore[arg-type]

    @property
    def empty(self) -> bool:
        return not self.networks and not self.names

    def describe(self) -> str:
        entries = [str(n) for n in self.networks] + sorted(self.names)
        return ", ".join(entries) if entries else "nothing"

    def check(self, url: str) -> Checked:
        """Parse, resolve and check ``url``; the address to open. Raises
        :class:`SourceRefused` naming why (the allow list, the address found)."""
        p = parse_url(url)
        if is_hls(p.target) and not self.allow_hls:
            raise SourceRefused("HLS playlists make the service fetch the URLs they list; "
                                "refused unless DCHM_STREAM_ALLOW_HLS is set")
        if self.empty:
            raise SourceRefused("URL sources are not allowed: DCHM_STREAM_ALLOW is empty (an "
                                "operator lists the camera hosts or networks)")
        try:
            found = [_address(a) for a in self.resolver(p.host, p.port)]
        except (OSError, UnicodeError, ValueError) as exc:
            raise SourceRefused(f"host {p.host!r} cannot be resolved ({exc})") from None
        if not found:
            raise SourceRefused(f"host {p.host!r} resolves to no address")
        if p.host.rstrip(".") not in self.names:
            bad = [a for a in found if not any(a in net for net in self.networks)]
            if bad:
                raise SourceRefused(f"host {p.host!r} resolves to {bad[0]}, which is not in "
                                    f"DCHM_STREAM_ALLOW ({self.describe()})")
        return Checked(url, p, str(found[0]))
