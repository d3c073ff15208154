"""``python -m relay.healthcheck [URL]``: exit 0 when the relay's /healthz answers 200.

The container's HEALTHCHECK and the systemd notes use it. The URL defaults to
``http://$QUADLINK_RELAY_HTTP/healthz`` (``127.0.0.1:8650`` if unset; a
``0.0.0.0`` host is asked on ``127.0.0.1``). Standard library only, one
request with a 2 s timeout, one line on stderr when unhealthy.
"""

from __future__ import annotations

import os
import sys
import urllib.error
import urllib.request

DEFAULT_HTTP = "127.0.0.1:8650"
TIMEOUT_S = 2.0


def default_url() -> str:
    hostport = os.environ.get("QUADLINK_RELAY_HTTP", DEFAULT_HTTP)
    host, _, port = hostport.rpartition(":")
    if host in ("0.0.0.0", "", "[::]"):
        host = "127.0.0.1"
    return f"http://{host}:{port}/healthz"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    url = args[0] if args else default_url()
    try:
        with urllib.request.urlopen(url, timeout=TIMEOUT_S) as resp:
            return 0 if resp.status == 200 else 1
    except urllib.error.HTTPError as exc:
        sys.stderr.write(f"relay healthcheck: {url}: HTTP {exc.code}\n")
    except (urllib.error.URLError, OSError) as exc:
        sys.stderr.write(f"relay healthcheck: {url}: {exc}\n")
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
