"""`khe-stage mitm`: a man-in-the-middle between the plant daemon and the controller (attack tool).

The plant connects to the proxy's listen address; the proxy connects to the controller and
forwards every frame, applying rules to the frames of chosen cycles (cycle k's two requests
have seq 8 + 2k and 9 + 2k, `plant_loop.cycle_of_seq`):

    xi_eps       multiply ε of Enc(ξ̄_j^θ) in the plant's requests by λ   (j, θ 1-based, as in Φ)
    psi_eps      multiply ε of Enc(Ψ̄_ij^θ) in the controller's replies by λ
    xi_replace   replace Enc(ξ̄_j^θ) by a fresh, validly tagged encryption of another value
                 (anyone can: the public key suffices); KHE accepts it, the consistency check not
    drop         drop the replies
    delay        hold the replies back for `seconds`
    replay       answer with the reply recorded for cycle `source_cycle` (seq rewritten)

Each rule applies for cycles t0_s ≤ k·T_s < t1_s.  A rule is a dict, e.g.
``{"kind": "psi_eps", "component": [6, 7, 2], "lam": 4, "t0_s": 5.0, "t1_s": 5.5}``.
Local sockets only; this is a test instrument, not a network tool.
"""
from __future__ import annotations

import logging
import socket
import threading
import time

from khe_stage.daemon.net import protocol
from khe_stage.daemon.net import address
from khe_stage.daemon.plant.loop import cycle_of_seq

log = logging.getLogger("khe_stage.mitm")


def _read(sock):
    head = protocol._recv_exact(sock, protocol.HEADER.size)
    length = protocol.HEADER.unpack(head)[4]
    return head, protocol._recv_exact(sock, length) if length else b""


class Mitm:
    def __init__(self, listen_address: str, upstream: str, rules: list[dict], Ts: float = 0.01, pk=None, m: int = 6, n: int = 7):
        self.listen_address = listen_address
        self.upstream = upstream
        self.rules = rules
        self.Ts = Ts
        self.pk = pk
        self.m, self.n = m, n
        self.recorded: dict = {}  # (cycle, seq parity) -> [reply frames]
        self.applied: list = []  # (cycle, rule kind) actually applied, for tests and reports
        self._stop = threading.Event()
        self._srv = None

    # ---- rules ----------------------------------------------------------------------------------
    def _active(self, seq: int, kinds):
        k = cycle_of_seq(seq)
        if k is None:
            return []
        t = k * self.Ts
        return [r for r in self.rules if r["kind"] in kinds and r.get("t0_s", 0.0) <= t + 1e-9 < r.get("t1_s", 1e18)]

    def _width(self) -> int:
        return self.pk.width

    def _request(self, head: bytes, payload: bytes) -> bytes:
        _, _, ftype, seq, _ = protocol.HEADER.unpack(head)
        rules = self._active(seq, ("xi_eps", "xi_replace")) if ftype == protocol.EVAL else []
        if not rules:
            return head + payload
        rows, cols, enc_xi = protocol.unpack_eval(payload, self.m, self.n, self._width())
        enc_xi = [list(p) for p in enc_xi]
        for r in rules:
            j, t = r["component"][0] - 1, r["component"][1] - 1
            if j not in cols:
                continue
            q = cols.index(j)
            c = enc_xi[q][t]
            if r["kind"] == "xi_eps":
                enc_xi[q][t] = c._replace(eps=c.eps * r["lam"] % self.pk.p)
            else:
                from khe_stage.daemon.encrypted import encoder
                from khe_stage.daemon.khe import textbook as khe_textbook

                m = encoder.ecd(r["value"], encoder.as_gain(r["gamma_xi"]), self.pk.p)[t]
                enc_xi[q][t] = khe_textbook.enc(self.pk, m)
            self.applied.append((cycle_of_seq(seq), r["kind"]))
        return protocol.frame(ftype, seq, protocol.pack_eval(rows, cols, enc_xi, self._width()))

    def _reply(self, head: bytes, payload: bytes, cols_of: dict, arrived: float) -> list[bytes] | None:
        """The frames to send the plant instead of this one (None: send nothing now)."""
        _, _, ftype, seq, _ = protocol.HEADER.unpack(head)
        k = cycle_of_seq(seq)
        frame = head + payload
        if k is not None:
            self.recorded.setdefault((k, seq % 2), []).append(frame)
        for r in self._active(seq, ("psi_eps",)):
            if ftype != protocol.EVAL_PART:
                break
            part = protocol.unpack_part(payload, len(cols_of.get(seq, [])), self._width())
            i, j, t = (x - 1 for x in r["component"])
            cols = cols_of[seq]
            if i in part.rows and j in cols:
                q = cols.index(j)
                pair = list(part.rows[i][q])
                if pair[t] is not protocol.BOTTOM:
                    pair[t] = pair[t]._replace(eps=pair[t].eps * r["lam"] % self.pk.p)
                    part.rows[i][q] = tuple(pair)
                    self.applied.append((k, "psi_eps"))
            frame = protocol.frame(ftype, seq, protocol.pack_part(part.part, part.last, part.eval_bottoms, part.rows, self._width(), part.computed_anyway))
        for r in self._active(seq, ("drop", "delay", "replay")):
            self.applied.append((k, r["kind"]))
            if r["kind"] == "drop":
                return None
            if r["kind"] == "delay":  # each frame leaves `seconds` after it arrived
                self._due = arrived + r["seconds"]
            if r["kind"] == "replay":
                old = self.recorded.get((r["source_cycle"], seq % 2))
                if old:
                    src = old[min(part_index(frame), len(old) - 1)]
                    return [protocol.frame(protocol.HEADER.unpack(src[:12])[2], seq, src[12:])]
        return [frame]

    # ---- plumbing -----------------------------------------------------------------------------
    def start(self) -> "Mitm":
        self._srv = address.listen(self.listen_address)
        self._srv.settimeout(0.2)
        threading.Thread(target=self._accept, daemon=True, name="mitm").start()
        return self

    def stop(self) -> None:
        self._stop.set()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                plant, _ = self._srv.accept()
            except socket.timeout:
                continue
            try:
                up = address.connect(self.upstream, 2.0)
                up.settimeout(None)
            except OSError:
                plant.close()
                continue
            cols_of: dict = {}
            threading.Thread(target=self._pump_requests, args=(plant, up, cols_of), daemon=True).start()
            threading.Thread(target=self._pump_replies, args=(up, plant, cols_of), daemon=True).start()
        self._srv.close()

    def _pump_requests(self, src, dst, cols_of) -> None:
        try:
            while True:
                head, payload = _read(src)
                _, _, ftype, seq, _ = protocol.HEADER.unpack(head)
                if ftype == protocol.EVAL and self.pk is not None:
                    k = payload[0]
                    c = payload[1 + k]
                    cols_of[seq] = list(payload[2 + k : 2 + k + c])
                dst.sendall(self._request(head, payload) if self.pk is not None else head + payload)
        except (OSError, protocol.ProtocolError, ConnectionError):
            src.close()
            dst.close()

    def _pump_replies(self, src, dst, cols_of) -> None:
        """Read replies as they come (timestamped on arrival); a second thread sends each when due."""
        import queue

        out: queue.SimpleQueue = queue.SimpleQueue()

        def sender():
            while True:
                item = out.get()
                if item is None:
                    return
                due, frames = item
                time.sleep(max(0.0, due - time.monotonic()))
                try:
                    for f in frames:
                        dst.sendall(f)
                except OSError:
                    return

        threading.Thread(target=sender, daemon=True).start()
        try:
            while True:
                head, payload = _read(src)
                arrived = time.monotonic()
                self._due = arrived
                frames = self._reply(head, payload, cols_of, arrived)
                if frames:
                    out.put((self._due, frames))
        except (OSError, protocol.ProtocolError, ConnectionError):
            out.put(None)
            src.close()
            dst.close()


def part_index(frame: bytes) -> int:
    """The part number of an EVAL_PART frame (0 for anything else)."""
    return frame[12] if protocol.HEADER.unpack(frame[:12])[2] == protocol.EVAL_PART and len(frame) > 12 else 0


def add_arguments(p) -> None:
    p.add_argument("--config", required=True, help="the daemon's config (for pk, T_s and Φ's shape)")
    p.add_argument("--listen", required=True, help="address the daemon connects to (unix:PATH)")
    p.add_argument("--upstream", required=True, help="the controller's address (unix:PATH)")
    p.add_argument("--rules", required=True, help="JSON file: a list of rules (see module docstring)")


def main(args) -> int:
    import json as _json

    from khe_stage.daemon.ops import config as _config
    from khe_stage.daemon.khe import keyfiles

    cfg = _config.load(args.config)
    design = _config.controller_design(cfg)
    pk = keyfiles.load_public_key(cfg["keys"]["public"])
    rules = _json.loads(open(args.rules).read())
    m, n = design.Phi.shape
    proxy = Mitm(args.listen, args.upstream, rules, cfg["controller"]["Ts"], pk, m, n).start()
    log.warning("MITM proxy %s -> %s with %d rules; Ctrl-C stops", args.listen, args.upstream, len(rules))
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        proxy.stop()
    return 0
