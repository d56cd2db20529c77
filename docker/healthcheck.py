"""Container health probe: exit 0 when the service's HTTP endpoint answers 200, else 1.

``python healthcheck.py`` probes ``/healthz`` (liveness: the servers listen); ``python healthcheck.py
/readyz`` probes readiness (model loaded and warmed up), which compose uses to start the demo only once the
service can answer. The port is ``$SLPRNET_HTTP_PORT`` (8000), the address ``$SLPRNET_HTTP_HOST`` unless
that is a wildcard (then loopback), over HTTPS when ``$SLPRNET_TLS_CERT`` is set. Standard library only: the
image has no curl.
"""

from __future__ import annotations

import os
import ssl
import sys
import urllib.error
import urllib.request
from collections.abc import Sequence

_WILDCARDS = {"", "0.0.0.0", "::", "[::]"}


def probe_url(path: str = "/healthz", environ: dict[str, str] | None = None) -> str:
    """The URL to probe for ``path`` under the service's HTTP settings in ``environ``."""
    env = os.environ if environ is None else environ
    host = env.get("SLPRNET_HTTP_HOST", "").strip()
    if host in _WILDCARDS:
        host = "127.0.0.1"
    elif ":" in host and not host.startswith("["):
        host = f"[{host}]"  # a bare IPv6 literal
    port = env.get("SLPRNET_HTTP_PORT", "").strip() or "8000"
    scheme = "https" if env.get("SLPRNET_TLS_CERT", "").strip() else "http"
    return f"{scheme}://{host}:{port}/{path.lstrip('/')}"


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    url = probe_url(args[0] if args else "/healthz")
    try:
        # The probe asks its own container over loopback whether it answers, not whether its certificate
        # is trusted (that is the clients' check), so it does not verify it.
        context = ssl._create_unverified_context() if url.startswith("https:") else None
        with urllib.request.urlopen(url, timeout=4, context=context) as response:
            ok = response.status == 200
    except (urllib.error.URLError, OSError) as exc:
        print(f"unhealthy: {url}: {exc}", file=sys.stderr)
        return 1
    if not ok:
        print(f"unhealthy: {url}: HTTP {response.status}", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
