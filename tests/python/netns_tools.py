"""Helpers the network-namespace test runs *inside* a namespace (`ip netns exec NS python netns_tools.py …`):

- `relay LISTEN_HOST LISTEN_PORT TARGET_HOST TARGET_PORT DELAY_S`: a UDP relay (QUIC is UDP) that forwards every
  datagram after DELAY_S seconds, in both directions, one upstream socket per client address — the link delay
  the development and CI kernels cannot add with `tc netem`;
- `subscribe ENDPOINT CA CERT KEY`: a Zenoh client (mTLS identity) printing one line per prediction or alert
  (`prediction ROBOT WINDOW_END_NS` / `alert ROBOT WINDOW_END_NS`), flushed, until killed.
"""

import asyncio
import json
import sys


class _Upstream(asyncio.DatagramProtocol):
    def __init__(self, relay, client):
        self.relay, self.client, self.transport = relay, client, None

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        self.relay.later(lambda: self.relay.transport.sendto(data, self.client))


class _Relay(asyncio.DatagramProtocol):
    def __init__(self, target, delay):
        self.target, self.delay, self.upstreams, self.transport = target, delay, {}, None
        self.loop = asyncio.get_event_loop()

    def connection_made(self, transport):
        self.transport = transport

    def later(self, fn):
        self.loop.call_later(self.delay, fn)

    def datagram_received(self, data, addr):
        up = self.upstreams.get(addr)
        if up is None:
            up = _Upstream(self, addr)
            self.upstreams[addr] = up
            self.loop.create_task(self.loop.create_datagram_endpoint(lambda: up, remote_addr=self.target))
        self.later(lambda: up.transport.sendto(data) if up.transport else None)


async def _relay(host, port, thost, tport, delay):
    loop = asyncio.get_event_loop()
    await loop.create_datagram_endpoint(lambda: _Relay((thost, tport), delay), local_addr=(host, port))
    print("relaying", flush=True)
    await asyncio.Event().wait()


def _subscribe(endpoint, ca, cert, key):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for k, v in [("root_ca_certificate", ca), ("connect_certificate", cert), ("connect_private_key", key)]:
        conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    conf.insert_json5("transport/link/tls/enable_mtls", "true")

    import threading

    # The two subscribers' callbacks run on Zenoh's threads, concurrently: `print` writes the text and the newline
    # separately, so two lines could interleave ("prediction r0 …alert r0 …"). One locked write per line.
    out = threading.Lock()

    def line(text):
        with out:
            sys.stdout.write(text + "\n")
            sys.stdout.flush()

    def printer(kind):
        def cb(s):
            try:
                m = json.loads(bytes(s.payload.to_bytes()))
                line(f"{kind} {m['robot']} {m['window_end_ns']}")
            except Exception as e:  # noqa: BLE001 — a bad sample is reported, not fatal
                line(f"bad {s.key_expr} {e}")
        return cb

    with zenoh.open(conf) as z:
        z.declare_subscriber("temu/v1/*/prediction", printer("prediction"))
        z.declare_subscriber("temu/v1/*/alert/slip", printer("alert"))
        line("subscribed")
        threading.Event().wait()


if __name__ == "__main__":
    if sys.argv[1] == "relay":
        h, p, th, tp, d = sys.argv[2:7]
        asyncio.run(_relay(h, int(p), th, int(tp), float(d)))
    elif sys.argv[1] == "subscribe":
        _subscribe(*sys.argv[2:6])
    else:
        sys.exit(f"unknown command {sys.argv[1]}")
