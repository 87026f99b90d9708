"""The meshcat server, bound to one address (``python -m frontend._meshcat_server --host H``).

meshcat's own server (``python -m meshcat.servers.zmqserver``, which ``meshcat.Visualizer()`` starts)
serves its page on every interface: it calls tornado's ``listen(port)`` without an address, although it
prints a 127.0.0.1 URL. This runs the same bridge with its web server bound to ``--host`` (loopback by
default, the service's host otherwise) and its ZeroMQ command socket on loopback, where only the
service's own view talks to it. It prints ``zmq_url=...`` and ``web_url=...`` as meshcat's does.
"""

from __future__ import annotations

import argparse
from typing import Any


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1", help="address the page is served on (default loopback)")
    args = parser.parse_args(argv)

    import tornado.web
    from meshcat.servers.zmqserver import ZMQWebSocketBridge

    listen = tornado.web.Application.listen

    def bound(self: Any, port: int, address: str = args.host, **kwargs: Any) -> Any:
        return listen(self, port, address=address, **kwargs)

    tornado.web.Application.listen = bound  # type: ignore[method-assign]
    bridge = ZMQWebSocketBridge(host="127.0.0.1")
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    # the address the page is served on (meshcat's own URL names the bridge's loopback); a wildcard
    # bind is reachable on loopback too, as the viser scene reports it
    shown = "127.0.0.1" if args.host in ("0.0.0.0", "::", "") else args.host
    shown = f"[{shown}]" if ":" in shown else shown
    print(f"web_url=http://{shown}:{bridge.fileserver_port}/static/", flush=True)
    try:
        bridge.run()
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
