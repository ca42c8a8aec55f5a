"""Who is alive on a rig and how they are doing: liveliness tokens plus status queries."""

from __future__ import annotations

import time

from protocol import keys
from protocol.codec import decode_status
from protocol.errors import ProtocolError
from protocol.session import TransportConfig


def rig_status(rig: str, transport: TransportConfig, timeout_s: float = 2.0) -> list[dict]:
    """One entry per node that has a liveliness token or answers a status query, sorted by name."""
    session = transport.open()
    try:
        nodes: dict[str, dict] = {}
        deadline = time.monotonic() + timeout_s
        # Peers' declarations arrive shortly after connecting: look until two rounds agree or time is up.
        previous: set[str] | None = None
        while time.monotonic() < deadline:
            alive = {keys.node_of(str(r.ok.key_expr)) for r in session.liveliness().get(keys.alive(rig), timeout=0.5)
                     if r.ok is not None}
            for reply in session.get(keys.status(rig), timeout=0.5):
                if reply.ok is None:
                    continue
                try:
                    st = decode_status(reply.ok.payload.to_bytes())
                except ProtocolError:
                    continue
                nodes[st.node] = {"node": st.node, "role": st.role, "state": st.state, "counters": st.counters,
                                  "gauges": st.gauges, "errors": list(st.errors), "alive": st.node in alive}
            for name in alive:
                nodes.setdefault(name, {"node": name, "role": "?", "state": "alive (no status)", "counters": {},
                                        "gauges": {}, "errors": [], "alive": True})
            if previous is not None and previous == set(nodes) and nodes:
                break
            previous = set(nodes)
            time.sleep(0.2)
        return [nodes[k] for k in sorted(nodes)]
    finally:
        session.close()


def format_status(rig: str, entries: list[dict]) -> str:
    if not entries:
        return f"rig {rig!r}: no live nodes found"
    lines = [f"rig {rig!r}: {len(entries)} node(s)"]
    for e in entries:
        rates = ", ".join(f"{k} {v:.3g}" for k, v in sorted(e["gauges"].items()))
        counters = ", ".join(f"{k} {v}" for k, v in sorted(e["counters"].items()) if v)
        lines.append(f"  {e['node']:12s} {e['role']:10s} {e['state']:10s} {rates}")
        if counters:
            lines.append(f"  {'':12s} {counters}")
        for err in e["errors"][-2:]:
            lines.append(f"  {'':12s} last error: {err}")
    return "\n".join(lines)
