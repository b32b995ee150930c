"""The controller's per-plant server: evaluates the encrypted controller for one plant.

It holds Enc(Φ̄), the public key and the homomorphic-operation key, never the decryption key
(it refuses to start when its config names one).  For each EVAL request it verifies Enc(ξ̄),
evaluates every product Enc(Ψ̄_ij^θ) = Eval(Enc(Φ̄_ij^θ), Enc(ξ̄_j^θ)) and answers in the
requested row order, the u row in its own first part so that the plant can actuate early.  In
the idle time after a reply it prepares the next period's randomizers (`ControllerEngine.refill`).

Robustness: a refused frame (malformed, out of sequence, of an unknown type, a second HELLO) gets
an ERROR frame and the connection is closed (`acceptor.MAX_REFUSED`), as is one that breaks framing
(bad magic, over the size cap, truncated, stalled mid-frame): a peer cannot hold a connection by
sending garbage.  SIGTERM and SIGINT stop it cleanly.
An EVAL followed by another frame before it is answered is skipped: the plant sends its next
request only after the last part of the previous one or its deadline, so that reply would arrive
late and be dropped; a server that fell behind (a stalled host) catches up at once instead of
answering every later request late too.

Where it runs (the process layout; `controller_process.workers`):

  * ``process`` (`khe-stage controller`, `service.ControllerService`): the accepting process
    takes every connection's handshake at once (`acceptor.Acceptor`: TLS, HELLO routed by its
    key-set fingerprint to one of the key sets of `keysets`, the first EVAL), and forks one
    worker process per plant that passed it; the worker is a `ControllerServer` for that key
    set serving that one connection (`serve_worker`) and exits with it.  N plants: N workers,
    scheduled over the cores by the kernel; a stranger never costs a worker.
Key rotation (docs/rotation.md): on a connection whose HELLO carries an epoch, a KEYS frame hands
this worker the next epoch's pk, sk_h and Enc(Φ̄) and the cycle from which they answer; it is
taken only over a link that can carry a key (a Unix peer of this uid or ``keys.rotate_peer_uid``,
or mutual TLS), checked, built into its own engine, confirmed with KEYS_REPLY, and its randomizers
prepared in idle time after the current engine's, so the switch is the choice of another engine
for the first request of the agreed cycle.  Every EVAL carries its epoch: one that is not the
epoch this worker holds for that cycle is refused (ERROR 6, `E_EPOCH`); every reply part carries
it back.  The first request of a new epoch ends the previous one: its engine is dropped and its
containers wiped (`khe.rotation.wipe`; no epoch key is ever written to disk here).

  * ``inline`` (`serve_forever`; the experiment's controller, tools/hazmat, which subclasses
    this class and fills `before_answer` and `send_part`): the same acceptor in this process,
    the config's own key set only, one plant served at a time; while it is served, the
    handshakes of others go on in its idle time, and a plant that completed its handshake
    meanwhile waits its turn for at most ``transport.idle_timeout_s``.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import select
import signal
import socket
import ssl
import time
import weakref
from collections import deque

from khe_stage.daemon.controller import keysets as keysets_mod
from khe_stage.daemon.controller.acceptor import MAX_REFUSED, Acceptor, second_hello
from khe_stage.daemon.khe import kernel
from khe_stage.daemon.khe import rotation as khe_rotation
from khe_stage.daemon.net import address, protocol, tls
from khe_stage.daemon.net.client import link_carries_keys
from khe_stage.daemon.ops import journal
from khe_stage.daemon.errors import UserError

log = logging.getLogger("khe_stage.controller")

# A frame that has begun must be complete within this time (however its bytes trickle in), or the
# peer is dropped: a stalled client must not hang the server.
FRAME_COMPLETION_TIMEOUT_S = 0.5
# Randomizers prepared between two looks at the socket (each costs ~6 exponentiations).
REFILL_CHUNK = 4


def kernel_choice(cfg):
    try:
        return kernel.Choice(cfg.crypto.kernel, cfg.crypto.arith)
    except RuntimeError as exc:
        raise UserError(f"{cfg.source}: {exc}") from None


class ControllerServer:
    def __init__(self, cfg, metrics=None, notifier=None, keyset=None, choice=None):
        """``cfg`` is the controller's validated `config.Config` (its keys, crypto, transport and
        controller_process sections are read); ``keyset`` (a `keysets.KeySet`, already loaded):
        serve that one instead of the config's own (a worker process)."""
        self._refusals = journal.RateLimited(log, burst=10, window_s=10.0)  # a peer sending garbage fills no journal
        self._connections = journal.RateLimited(log, burst=10, window_s=10.0)  # nor one that reconnects in a loop
        self._greeted = False  # the connection being served has completed HELLO (its lines are INFO)
        keyset_given = keyset is not None
        if keyset is None:
            keyset = keysets_mod.load_all(dataclasses.replace(cfg, keys=dataclasses.replace(cfg.keys, key_sets_dir=None)))[0]
        self.keyset = keyset
        self.keys, self.transport, self.realtime = cfg.keys, cfg.transport, cfg.controller_process.realtime
        self.pk = keyset.pk
        self.hello = keyset.hello  # of the file as served (an attack changes the engine's copy only)
        self._enc_phi_seen = self._enc_phi_stat()  # a later change of the file is said once (_check_enc_phi_file)
        if choice is None:
            choice = kernel_choice(cfg)
            log.info("KHE kernel: %s", kernel.name(choice))
        self.engine = self._base_engine = keyset.engine(choice)
        log.info("KHE products at %d bits: %s", self.pk.bits, self.engine.khe.arith)
        self.choice = choice
        self.rotate_peer_uid = cfg.keys.rotate_peer_uid
        self._epochs: dict = {}  # rotation, per connection: epoch -> (switch cycle, engine, fingerprint)
        self._epoch = 0  # the epoch of the last request served
        self._retired: list = []  # engines of ended epochs, erased in idle time
        # agreed epochs' engines whose Evals are all prepared: not scanned again in every idle
        # step (an engine not yet current consumes none; the scan of a full one, ~25 µs, ran a
        # few times a period for a whole epoch and was most of the "key set" CPU reported)
        self._ready = weakref.WeakSet()
        self.keys_cpu_s = 0.0  # this connection's CPU on key sets: install, verification, randomizers
        self.max_frame = self.transport.max_frame_bytes
        self.tls = tls.TlsSettings.from_config(self.transport.tls)
        worker = keyset_given
        self.tls_context = tls.server_context(self.tls) if self.tls is not None and not worker else None  # a worker's TLS is set up already
        self.address = self.transport.address
        self.metrics = metrics
        self.notifier = notifier
        self._stop = False
        self.spin = False  # decided when serving starts (`realtime.apply`)
        self.requests = 0
        self.errors = 0
        self.skipped = 0  # requests left unanswered because the plant had already sent the next (_serve)
        self._acceptor = None  # inline: the handshakes of others, advanced in idle time
        self._waiting = deque()  # inline: plants that completed their handshake while one is served

    def stop(self, *_):
        self._stop = True

    def _enc_phi_stat(self):
        try:
            st = os.stat(self.keyset.enc_phi_path)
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
                        "(digest %s): restart it to serve the new file", self.keyset.enc_phi_path, self.hello.phi_digest.hex()[:16])

    # ---- serving --------------------------------------------------------------------------
    def serve_forever(self, ready=None) -> None:
        """Inline: serve the config's key set, one plant at a time, in this process."""
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT):
            signal.signal(sig, self.stop)
        from khe_stage.daemon.ops import realtime

        rt = self.realtime
        rt_state = realtime.apply(rt, "controller")
        realtime.cover_threads(rt, rt_state)  # the metrics server, the attack interface (realtime.py)
        self.spin = rt_state.spin
        realtime.bound_gil_handover()
        self.engine.refill()
        realtime.freeze_gc(rt.gc_freeze)
        srv = address.listen(self.address, backlog=max(address.BACKLOG, self.transport.max_pending))
        self._acceptor = acc = Acceptor(srv, self.transport, [self.keyset], self.tls, self.tls_context, self.metrics)
        log.info("controller listening on %s (key set %s, %d-bit, Φ %dx%d)", self.address,
                 self.pk.fingerprint(), self.pk.bits, self.engine.m, self.engine.n)
        if ready:
            ready()
        try:
            while not self._stop:
                if self.notifier:
                    self.notifier.watchdog()
                if not self._waiting:
                    self._waiting.extend(acc.step(0.2))
                    continue
                h = self._waiting.popleft()
                if time.monotonic() - h.connected_at > self.transport.hello_timeout_s + self.transport.idle_timeout_s:
                    self._refusals.log(logging.WARNING, "dropping plant from %s: it waited longer than %g s while another was served "
                                       "(this controller serves one plant at a time)", h.source, self.transport.idle_timeout_s)
                    h.sock.close()
                    continue
                self._check_enc_phi_file()
                acc.served += 1
                acc.served_by_source[h.source] += 1
                try:
                    self.serve_connection(h)
                finally:
                    acc.served -= 1
                    acc.served_by_source[h.source] -= 1
        finally:
            for h in self._waiting:
                h.sock.close()
            acc.close()
            rt_state.release()
            srv.close()
            address.unlink(self.address)
            log.info("controller stopped after %d requests (%d errors)", self.requests, self.errors + acc.errors)

    def serve_worker(self, handoff, spin: bool) -> None:
        """A worker process: serve the one plant of ``handoff`` until it leaves, then return."""
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT):
            signal.signal(sig, self.stop)
        self.spin = spin
        self.engine.refill()  # this worker's own randomizers, all of them before its first request (a warm-up)
        self.serve_connection(handoff)

    def serve_connection(self, h) -> None:
        """Serve one plant that completed its handshake (an `acceptor.Handoff`), with its lines."""
        conn = h.sock
        self._greeted = True  # it completed HELLO (its "plant connected" line is the acceptor's): its lines are INFO, rate-limited
        log.debug("serving key set %s for %s", h.hello.fingerprint, h.source)
        try:
            self._serve(conn, h)
            self._connection_line("plant disconnected (key set %s; %d requests served, %d skipped as already late)",
                                  h.hello.fingerprint, self.requests, self.skipped)
        except (ConnectionError, TimeoutError, ssl.SSLError) as exc:  # an ordinary end of a connection (a TLS peer's
            # EOF without close_notify included): one line
            self._connection_line("plant disconnected (key set %s; %d requests served, %d skipped as already late): %s",
                                  h.hello.fingerprint, self.requests, self.skipped,
                                  getattr(exc, "strerror", None) or getattr(exc, "reason", None) or type(exc).__name__)
        except Exception:  # never let one connection take the server down
            log.exception("connection ended by an unexpected error")
        finally:
            conn.close()

    def _connection_line(self, msg: str, *args) -> None:
        """A line about the served connection: INFO, rate-limited, for a plant that completed
        HELLO; DEBUG for a peer that never did (a stranger costs no INFO line)."""
        if self._greeted:
            self._connections.log(logging.INFO, msg, *args)
        else:
            log.debug("peer before HELLO: " + msg, *args)

    def _send_error(self, conn, seq: int, code: int, msg: str, closing: bool = False) -> None:
        self.errors += 1
        self._refusals.log(logging.WARNING, "%srequest %d refused: %s", "dropping peer: " if closing else "", seq, msg)  # rate-limited, clipped
        if self.metrics:
            self.metrics.bad_request(code)
        try:
            conn.sendall(protocol.frame(protocol.ERROR, seq, protocol.error_payload(code, msg)))
        except OSError:
            pass

    # ---- key rotation (module docstring) --------------------------------------------------------
    def _start_rotation(self, hello) -> None:
        """A new connection: only the configured key set (epoch 0) is held; a rotating plant's
        later epochs come in KEYS frames on this connection."""
        for e, (_switch, engine, _fp) in self._epochs.items():
            if e != 0:
                self._erase_engine(engine)
        while self._retired:
            self._erase_engine(self._retired.pop())
        if self._epochs:
            self.engine = self._base_engine  # inline: the next plant starts on the configured set
        self._epochs = {0: (0, self.engine, self.pk.fingerprint())} if hello.epoch is not None else {}
        self._epoch = 0
        self.keys_cpu_s = 0.0

    def _keys(self, conn, seq: int, payload: bytes) -> None:
        """A KEYS frame: check the link and the key set, build its engine, answer KEYS_REPLY."""
        t0 = time.thread_time()
        epoch = None
        try:
            ok, why = link_carries_keys(conn, self.tls is not None, self.rotate_peer_uid)
            if not ok:
                raise ValueError(f"this link cannot carry a key: {why}")
            ks = protocol.unpack_keys(payload, self.engine.m, self.engine.n, self.pk.width)
            epoch = ks.epoch
            if epoch in self._epochs:
                accepted, msg = True, f"epoch {epoch} already held"  # a re-sent hand-over
            else:
                if epoch <= max(self._epochs, default=0):
                    raise ValueError(f"epoch {epoch} is not after epoch {max(self._epochs)}, held here")
                khe_rotation.check_epoch_keys(ks.pk, ks.skh, self.pk.width, self.pk.bits)
                from khe_stage.daemon.encrypted.engines import ControllerEngine
                from khe_stage.daemon.encrypted.matrix import EncryptedMatrix

                fp = ks.pk.fingerprint()
                engine = ControllerEngine(ks.pk, ks.skh, EncryptedMatrix(ks.cts, self.keyset.enc_phi.gamma, fp), choice=self.choice)
                engine.group_rows = self.engine.group_rows
                self._epochs[epoch] = (ks.switch_cycle, engine, fp)
                accepted, msg = True, f"epoch {epoch} from cycle {ks.switch_cycle}"
                log.info("epoch %d key set %s received; it answers from cycle %d", epoch, fp, ks.switch_cycle)
        except (ValueError, protocol.ProtocolError) as exc:
            accepted, msg = False, str(exc)
            self._refusals.log(logging.WARNING, "key hand-over refused: %s", msg)
            if self.metrics:
                self.metrics.bad_request(protocol.E_EPOCH)
        self.keys_cpu_s += time.thread_time() - t0
        conn.sendall(protocol.frame(protocol.KEYS_REPLY, seq, protocol.pack_keys_reply(
            epoch if epoch is not None else 0xFFFFFFFF, accepted, round(1e6 * self.keys_cpu_s), msg)))

    def _epoch_of(self, payload: bytes, cycle: int | None) -> bytes:
        """A rotating connection's EVAL: its payload without the trailer, once its epoch is the one
        this worker holds for the request's cycle; the engine switched to it (and the epochs before
        it erased) at the first request of a new epoch.  Else ProtocolError(E_EPOCH)."""
        body, epoch, kid = protocol.split_epoch(payload)
        held = [e for e, (switch, _eng, _fp) in self._epochs.items() if cycle is None or switch <= cycle]
        want = max(held) if cycle is not None else self._epoch
        if epoch != want or epoch not in self._epochs or protocol.key_id(self._epochs[epoch][2]) != kid:
            raise protocol.ProtocolError(protocol.E_EPOCH, f"a request of epoch {epoch} for cycle {cycle}: this controller holds "
                                         f"epoch {want} for that cycle (its key set was not handed over, or the request is not this epoch's)")
        if epoch != self._epoch or self.engine is not self._epochs[epoch][1]:
            self.engine = self._epochs[epoch][1]
            for e in [e for e in self._epochs if e < epoch]:
                _switch, engine, fp = self._epochs.pop(e)
                if e != 0:
                    self._retired.append(engine)  # erased in idle time (`_refill_step`), not before this answer
                log.debug("epoch %d (key set %s) ended at cycle %s", e, fp, cycle)
            self._epoch = epoch
        return body

    @staticmethod
    def _erase_engine(engine) -> None:
        """Drop what can be dropped of an ended epoch's engine (`khe.rotation.wipe`: Python's
        numbers cannot be overwritten, only released)."""
        khe_rotation.wipe(engine.phi, engine._verified, engine._prepared)
        engine.skh = engine.khe = None

    def _refill_step(self) -> bool:
        """Idle time: the current engine's randomizers first, then an agreed epoch's; True when
        nothing is left to prepare.  An epoch ended at the last switch is erased first."""
        if self._retired:
            t0 = time.thread_time()
            self._erase_engine(self._retired.pop())
            self.keys_cpu_s += time.thread_time() - t0
            return False
        if not self.engine.refill(budget=REFILL_CHUNK):
            return False
        for _switch, engine, _fp in self._epochs.values():
            if engine is not self.engine and engine not in self._ready:
                t0 = time.thread_time()
                done = engine.refill(budget=REFILL_CHUNK)
                self.keys_cpu_s += time.thread_time() - t0
                if not done:
                    return False
                self._ready.add(engine)
        return True

    def _serve(self, conn: socket.socket, h) -> None:
        spin = self.spin
        self._start_rotation(h.hello)
        hello = h.hello
        refused = h.refused
        last_seq = -1
        # No lock-out: only a served request restarts the idle timer (a refused frame does not),
        # and a refused frame closes the connection (MAX_REFUSED).
        t = self.transport
        give_up = time.monotonic() + t.idle_timeout_s
        frames = list(h.frames)  # read by the acceptor, not answered yet
        while not self._stop:
            if frames:
                ftype, seq, payload = frames.pop(0)
            else:
                if time.monotonic() > give_up:
                    self._refusals.log(logging.WARNING, "dropping peer: no request served for %g s", t.idle_timeout_s)
                    return
                r = _readable_now(conn)
                # Idle time: prepare the next randomizers a few at a time, going back to the socket
                # between chunks so a request never waits behind precomputation.
                while not r and not self._refill_step():
                    r = _readable_now(conn)
                if not r:
                    r = self._wait(conn, max(0.0, min(0.2, give_up - time.monotonic())), spin)
                if self.notifier:
                    self.notifier.watchdog()
                if not r:
                    continue
                try:
                    ftype, seq, payload = protocol.read_frame(conn, self.max_frame, time.monotonic() + FRAME_COMPLETION_TIMEOUT_S)
                except protocol.PeerClosed:
                    return
                except protocol.ProtocolError as exc:
                    # the refused frame's seq where its header was read (101, 102), else 0 (100)
                    self._send_error(conn, exc.seq if exc.seq is not None else 0, exc.code, str(exc), closing=True)
                    return  # framing is lost: drop this plant
                except socket.timeout:
                    self._refusals.log(logging.WARNING, "dropping peer: a frame not complete within %g s", FRAME_COMPLETION_TIMEOUT_S)
                    return
                except OSError as exc:
                    self._connection_line("peer gone: %s", exc.strerror or exc.__class__.__name__)
                    return
            try:
                if ftype == protocol.HELLO:
                    raise second_hello(self.hello, payload)
                elif ftype == protocol.KEYS and hello.epoch is not None:
                    self._keys(conn, seq, payload)
                elif ftype == protocol.EVAL:
                    if seq <= last_seq:
                        raise protocol.ProtocolError(protocol.E_SEQUENCE, f"seq {seq} not after {last_seq}")
                    last_seq = seq
                    if frames or _readable_now(conn):
                        # The plant sent another frame after this request: EVALs are not pipelined,
                        # so this one's deadline has passed and its reply would be dropped there.
                        # Skipping it lets a worker that fell behind (a stalled host) catch up at
                        # once instead of answering every later request late too.
                        self.skipped += 1
                        log.debug("request %d skipped: the plant has sent the next one", seq)
                    else:
                        cycle = protocol.cycle_of_seq(seq, hello.first_cycle)
                        if hello.epoch is not None:
                            payload = self._epoch_of(payload, cycle)
                        self._eval(conn, seq, payload, cycle)
                else:
                    raise protocol.ProtocolError(protocol.E_TYPE, f"unknown frame type 0x{ftype:02x}")
            except protocol.ProtocolError as exc:
                refused += 1
                closing = exc.fatal or ftype == protocol.HELLO or refused >= MAX_REFUSED
                self._send_error(conn, seq, exc.code, str(exc), closing)
                if closing:
                    return
                continue
            refused = 0
            give_up = time.monotonic() + t.idle_timeout_s

    def _wait(self, conn, timeout_s: float, spin: bool) -> bool:
        """Wait for the served plant's next frame; inline, the handshakes of others go on meanwhile."""
        acc = self._acceptor
        if acc is None:
            return _wait_readable(conn, timeout_s, spin)
        if tls.pending(conn):
            return True
        ready = []
        acc.watch(conn, lambda: ready.append(True))
        try:
            give_up = time.monotonic() + timeout_s
            while not ready:
                left = give_up - time.monotonic()
                self._waiting.extend(acc.step(0.0 if spin else max(0.0, left)))
                if left <= 0:
                    break
        finally:
            acc.unwatch(conn)
        return bool(ready) or _readable_now(conn)

    def _eval(self, conn, seq: int, payload: bytes, cycle: int | None) -> None:
        t0 = time.perf_counter()
        rows, cols, enc_xi, by_column = protocol.unpack_eval(payload, self.engine.m, self.engine.n, self.pk.width)
        self.before_answer(cycle, by_column)
        self.requests += 1
        bottoms = []
        # Part by part in the plant's order (rows: u alone first; columns: one each): the plant
        # decrypts one part while the next is evaluated here, and actuates as soon as u is in.
        for part, last, bottoms, out in self.engine.answer(rows, cols, enc_xi, by_column=by_column):
            self.send_part(conn, seq, part, last, bottoms, out, cols, enc_xi)
        if self.metrics:
            self.metrics.request_done(time.perf_counter() - t0, bottoms)

    # The two extension points of a request (the experiment's controller, tools/hazmat, uses them).
    def before_answer(self, cycle: int | None, by_column: bool) -> None:
        """Called with the request's cycle (None: a warm-up) before it is evaluated; raise a
        `protocol.ProtocolError` to refuse the request."""

    def send_part(self, conn, seq: int, part: int, last: bool, bottoms, out: dict, cols, enc_xi) -> None:
        """Send one reply part (an EVAL_PART frame)."""
        payload = protocol.pack_part(part, last, bottoms, out, self.pk.width)
        if self._epochs:  # a rotating connection: the part says which epoch's key set made it
            payload += protocol.epoch_trailer(self._epoch, self._epochs[self._epoch][2])
        conn.sendall(protocol.frame(protocol.EVAL_PART, seq, payload))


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
