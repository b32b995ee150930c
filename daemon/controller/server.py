"""The controller process: evaluates the encrypted controller for one plant at a time.

It holds Enc(Φ̄), the public key and the homomorphic-operation key, never the decryption key
(it refuses to start when its config names one).  For each EVAL request it verifies Enc(ξ̄),
evaluates every product Enc(Ψ̄_ij^θ) = Eval(Enc(Φ̄_ij^θ), Enc(ξ̄_j^θ)) and answers in the
requested row order, the u row in its own first part so that the plant can actuate early.  In
the idle time after a reply it prepares the next period's randomizers (`ControllerEngine.refill`).

Robustness: a malformed request gets an ERROR frame and the connection stays open; a frame that
breaks framing (bad magic, over the size cap, truncated, stalled mid-frame) closes the connection;
either way the server goes on to accept the next plant.  SIGTERM and SIGINT stop it cleanly.
"""
from __future__ import annotations

import logging
import os
import select
import signal
import socket
import ssl
import time
from pathlib import Path

from khe_stage.daemon.khe import keyfiles
from khe_stage.daemon.net import address, protocol, tls
from khe_stage.daemon.ops import journal
from khe_stage.daemon.encrypted import encoder
from khe_stage.daemon.encrypted.engines import ControllerEngine
from khe_stage.daemon.encrypted.matrix import EncryptedMatrix
from khe_stage.daemon.errors import UserError
from khe_stage.daemon.khe.types import BOTTOM

log = logging.getLogger("khe_stage.controller")

# A frame that has begun must be complete within this time (however its bytes trickle in), or the
# peer is dropped: a stalled client must not hang the server.
FRAME_COMPLETION_TIMEOUT_S = 0.5
# Randomizers prepared between two looks at the socket (each costs ~6 exponentiations).
REFILL_CHUNK = 4


class ControllerServer:
    def __init__(self, cfg: dict, metrics=None, notifier=None):
        self._refusals = journal.RateLimited(log, burst=10, window_s=10.0)  # a peer sending garbage fills no journal
        keys = cfg["keys"]
        if keys.get("decryption"):
            raise UserError(
                f"{cfg.get('_source', 'config')}: keys.decryption is set; the controller process must never "
                "hold the decryption key: remove it from the controller's config"
            )
        if not keys.get("homomorphic"):
            raise UserError(f"{cfg.get('_source', 'config')}: keys.homomorphic: is required for the controller")
        self.cfg = cfg
        self.pk = keyfiles.load_public_key(keys["public"])
        skh = keyfiles.load_homomorphic_key(keys["homomorphic"], self.pk)
        try:
            enc_phi = EncryptedMatrix.load(keys["enc_phi"], self.pk)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        configured = encoder.as_gain(cfg["crypto"]["gamma_phi"])
        if enc_phi.gamma != configured:
            raise UserError(f"{keys['enc_phi']}: Enc(Φ̄) was made with γΦ = {enc_phi.gamma}, but crypto.gamma_phi is {configured}: "
                            "re-run khe-stage encrypt-phi, or fix the config")
        self.hello = protocol.Hello.of(self.pk, enc_phi)  # of the file as served (an attack changes the engine's copy only)
        self._enc_phi_seen = self._enc_phi_stat()  # a later change of the file is said once (_check_enc_phi_file)
        self.engine = ControllerEngine(self.pk, skh, enc_phi)
        self.max_frame = cfg["transport"]["max_frame_bytes"]
        self.tls = tls.TlsSettings.from_config(cfg["transport"]["tls"])
        self.tls_context = tls.server_context(self.tls) if self.tls is not None else None
        self.address = cfg["transport"]["address"]
        self.metrics = metrics
        self.notifier = notifier
        # Experiment-only hooks, injected from tools/ and absent otherwise: the attack test
        # interface (tools/attack.py) and the products refused with detection ignored (tools/unchecked.py).
        self.attack = None
        self.compute_anyway = None
        self._stop = False
        self.spin = False  # decided when serving starts (`realtime.apply`)
        self.requests = 0
        self.errors = 0

    def stop(self, *_):
        self._stop = True

    def _enc_phi_stat(self):
        try:
            st = os.stat(self.cfg["keys"]["enc_phi"])
            return st.st_ino, st.st_mtime_ns, st.st_size
        except OSError:
            return None

    def _check_enc_phi_file(self) -> None:
        """One line when keys.enc_phi changed on disk since it was loaded: this process goes on
        serving the Enc(Φ̄) it loaded, and a plant that binds the new file will be refused."""
        now = self._enc_phi_stat()
        if now != self._enc_phi_seen:
            self._enc_phi_seen = now
            log.warning("%s changed on disk since this controller loaded it; it keeps serving the Enc(Φ̄) it loaded "
                        "(digest %s): restart it to serve the new file", self.cfg["keys"]["enc_phi"], self.hello.phi_digest.hex()[:16])

    # ---- serving --------------------------------------------------------------------------
    def serve_forever(self, ready=None) -> None:
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT):
            signal.signal(sig, self.stop)
        from khe_stage.daemon.ops import realtime

        rt = self.cfg["controller_process"]["realtime"]
        rt_state = realtime.apply(rt, "controller")
        realtime.cover_threads(rt, rt_state)  # the metrics server, the attack interface (realtime.py)
        self.spin = rt_state.spin
        realtime.bound_gil_handover()
        self.engine.refill()
        realtime.freeze_gc(rt["gc_freeze"])
        srv = address.listen(self.address)
        log.info("controller listening on %s (key set %s, %d-bit, Φ %dx%d)", self.address,
                 self.pk.fingerprint(), self.pk.bits, self.engine.m, self.engine.n)
        if ready:
            ready()
        try:
            while not self._stop:
                r, _, _ = select.select([srv], [], [], 0.2)
                if self.notifier:
                    self.notifier.watchdog()
                if not r:
                    continue
                conn, _ = srv.accept()
                self._check_enc_phi_file()
                address.tune(conn)
                conn = self._secure(conn)
                if conn is None:
                    continue
                log.info("plant connected")
                try:
                    self._serve(conn)
                    log.info("plant disconnected")
                except (ConnectionError, TimeoutError) as exc:  # an ordinary end of a connection: one line
                    log.info("plant disconnected: %s", exc.strerror or type(exc).__name__)
                except Exception:  # never let one connection take the server down
                    log.exception("connection ended by an unexpected error")
                finally:
                    conn.close()
        finally:
            rt_state.release()
            srv.close()
            address.unlink(self.address)
            log.info("controller stopped after %d requests (%d errors)", self.requests, self.errors)

    def _secure(self, conn):
        """The TLS handshake and the peer-name check, within the HELLO timeout (None: refused)."""
        if self.tls_context is None:
            return conn
        try:
            conn.settimeout(self.cfg["transport"]["hello_timeout_s"])
            secured = self.tls_context.wrap_socket(conn, server_side=True)
            tls.check_peer(secured, self.tls)
            return secured
        except (ssl.SSLError, OSError) as exc:
            self._refusals.log(logging.WARNING, "dropping peer: TLS refused (%s)", exc)
            conn.close()
            return None

    def _send_error(self, conn, seq: int, code: int, msg: str) -> None:
        self.errors += 1
        self._refusals.log(logging.WARNING, "request %d refused: %s", seq, msg)  # rate-limited, clipped
        if self.metrics:
            self.metrics.bad_request(code)
        try:
            conn.sendall(protocol.frame(protocol.ERROR, seq, protocol.error_payload(code, msg)))
        except OSError:
            pass

    def _serve(self, conn: socket.socket) -> None:
        from khe_stage.daemon.ops import realtime

        spin = self.spin
        last_seq = -1
        hello = None
        # No lock-out: a peer must say HELLO soon after connecting, and then send a complete frame
        # at least every idle_timeout_s; else it is dropped and the next one (queued) is served.
        t = self.cfg["transport"]
        give_up = time.monotonic() + t["hello_timeout_s"]
        while not self._stop:
            if time.monotonic() > give_up:
                self._refusals.log(logging.WARNING, "dropping peer: %s", "no HELLO within %g s" % t["hello_timeout_s"] if hello is None
                            else "no request for %g s" % t["idle_timeout_s"])
                return
            r = _readable_now(conn)
            # Idle time: prepare the next randomizers a few at a time, going back to the socket
            # between chunks so a request never waits behind precomputation.
            while not r and not self.engine.refill(budget=REFILL_CHUNK):
                r = _readable_now(conn)
            if not r:
                r = _wait_readable(conn, max(0.0, min(0.2, give_up - time.monotonic())), spin)
            if self.notifier:
                self.notifier.watchdog()
            if not r:
                continue
            try:
                ftype, seq, payload = protocol.read_frame(conn, self.max_frame, time.monotonic() + FRAME_COMPLETION_TIMEOUT_S)
            except protocol.PeerClosed:
                return
            except protocol.ProtocolError as exc:
                self._send_error(conn, 0, exc.code, str(exc))
                return  # framing is lost: drop this plant, accept the next
            except socket.timeout:
                self._refusals.log(logging.WARNING, "dropping peer: a frame not complete within %g s", FRAME_COMPLETION_TIMEOUT_S)
                return
            except OSError as exc:
                log.info("peer gone: %s", exc.strerror or exc.__class__.__name__)
                return
            try:
                if ftype == protocol.HELLO:
                    hello = self._hello(conn, seq, payload)
                elif ftype == protocol.EVAL:
                    if hello is None:
                        raise protocol.ProtocolError(protocol.E_SEQUENCE, "EVAL before HELLO")
                    if seq <= last_seq:
                        raise protocol.ProtocolError(protocol.E_SEQUENCE, f"seq {seq} not after {last_seq}")
                    last_seq = seq
                    self._eval(conn, seq, payload, protocol.cycle_of_seq(seq, hello.first_cycle))
                else:
                    raise protocol.ProtocolError(protocol.E_TYPE, f"unknown frame type 0x{ftype:02x}")
            except protocol.ProtocolError as exc:
                self._send_error(conn, seq, exc.code, str(exc))
                if exc.fatal or ftype == protocol.HELLO:
                    return  # a refused HELLO ends the connection: it never goes on under an old key set
            if hello is not None:
                give_up = time.monotonic() + t["idle_timeout_s"]

    def _hello(self, conn, seq: int, payload: bytes):
        h = protocol.Hello.unpack(payload)
        why = self.hello.mismatch(h)
        if why is not None:
            raise protocol.ProtocolError(protocol.E_KEYSET, f"refused by the controller: {why}")
        conn.sendall(protocol.frame(protocol.HELLO_OK, seq, self.hello.pack()))
        return h

    def _eval(self, conn, seq: int, payload: bytes, cycle: int | None) -> None:
        t0 = time.perf_counter()
        rows, cols, enc_xi, by_column = protocol.unpack_eval(payload, self.engine.m, self.engine.n, self.pk.width)
        if by_column and self.compute_anyway is not None:
            raise protocol.ProtocolError(protocol.E_MALFORMED, "this experiment-only controller answers by row only")
        self.requests += 1
        if self.attack is not None:
            self.attack.apply(self.engine, cycle)
        w = self.pk.width
        bottoms = []
        # Part by part in the plant's order (rows: u alone first; columns: one each): the plant
        # decrypts one part while the next is evaluated here, and actuates as soon as u is in.
        for part, last, bottoms, out, forced in self.engine.answer(rows, cols, enc_xi, self.compute_anyway, by_column=by_column):
            if forced:  # EXPERIMENT ONLY (detection ignored): the refused products, in a frame of their own
                conn.sendall(protocol.frame(protocol.UNCHECKED, seq, protocol.pack_unchecked(rows[part], forced, w)))
            conn.sendall(protocol.frame(protocol.EVAL_PART, seq, protocol.pack_part(part, last, bottoms, out, w)))
        if self.metrics:
            self.metrics.request_done(time.perf_counter() - t0, bottoms)


def _readable_now(conn) -> bool:
    return tls.pending(conn) > 0 or bool(select.select([conn], [], [], 0.0)[0])


def _wait_readable(conn: socket.socket, timeout_s: float, spin: bool) -> bool:
    """Wait up to ``timeout_s`` for data: in select, or by polling (`realtime.spins`); data
    already decrypted inside an SSL socket counts (select cannot see it)."""
    if tls.pending(conn):
        return True
    if not spin:
        return bool(select.select([conn], [], [], timeout_s)[0])
    give_up = time.monotonic() + timeout_s
    while time.monotonic() < give_up:
        if _readable_now(conn):
            return True
    return False
