"""Assembling the plant daemon from a validated config: keys, Φ, bounds, driver, link, log."""
from __future__ import annotations

import gc
import logging
import math

from khe_stage.daemon.control import analysis
from khe_stage.daemon.control.reference import Reference
from khe_stage.daemon.encrypted import matrix
from khe_stage.daemon.encrypted.engines import PlantCrypto
from khe_stage.daemon.errors import UserError
from khe_stage.daemon.khe import kernel, keyfiles
from khe_stage.daemon.net import protocol
from khe_stage.daemon.net.client import ControllerClient
from khe_stage.daemon.net.tls import TlsSettings
from khe_stage.daemon.ops import config
from khe_stage.daemon.ops.config import Config
from khe_stage.daemon.plant.cyclelog import CycleLog
from khe_stage.daemon.plant.loop import PlantLoop

log = logging.getLogger("khe_stage.daemon")


def kernel_choice(cfg: Config) -> kernel.Choice:
    """crypto.kernel and crypto.arith as the kernel's own value (refused where c is not built)."""
    try:
        return kernel.Choice(cfg.crypto.kernel, cfg.crypto.arith)
    except RuntimeError as exc:
        raise UserError(f"{cfg.source}: {exc}") from None


def predict_u_for_config(cfg: Config, design=None) -> analysis.UPrediction:
    """`analysis.predict_u` for a validated config: its design model, reference, ξ bounds, and
    the configured driver's current limit (and, for driver 'sim', its start position and load)."""
    design = design or config.controller_design(cfg)
    Ap, Bp, Cp = config.plant_matrices(cfg)
    limit = cfg.driver.max_current_amperes()
    sim = cfg.driver.sim if cfg.driver.name == "sim" else None
    return analysis.predict_u(design, Ap, Bp, Cp, Reference.from_config(cfg.reference), cfg.controller.Ts,
                              u_limit=math.inf if limit is None else float(limit),
                              y0=sim.initial_position_m if sim else 0.0,
                              load_a=sim.load_disturbance_amperes if sim else 0.0, xi_bounds=config.xi_bounds(cfg))


def u_bound_problem(cfg: Config, design=None, prediction: analysis.UPrediction | None = None) -> str | None:
    """One line refusing the config when its honest ǔ can reach crypto.u_bound_amperes, else None."""
    p = prediction or predict_u_for_config(cfg, design)
    bound = cfg.crypto.u_bound_amperes
    if p.worst_a < bound:
        return None
    unstable = "" if p.stable else " (the nominal closed loop is unstable)"
    return (f"{cfg.source}: crypto.u_bound_amperes: {bound:g} A is below the worst honest |ǔ| = {p.worst_a:.3g} A "
            f"that the analysis predicts for this controller and reference ({p.where}){unstable}: every such ǔ would be a "
            f"decoding fault and the stage would stay at 0 A; raise crypto.u_bound_amperes above {p.worst_a:.3g} A, or lower the "
            f"gains or the reference's steps")


def make_plant_loop(cfg: Config, log_path=None, metrics=None, notifier=None, driver=None, link=None, clock=None,
                    detection=None, client_class=ControllerClient) -> tuple[PlantLoop, CycleLog | None]:
    """The loop of a validated config; ``driver``, ``link``, ``clock``, ``detection`` (the ⊥
    policy) and ``client_class`` (the link's) replace the configured ones: tests, virtual time,
    and the experiments of tools/hazmat."""
    keys = cfg.keys
    if not keys.decryption:
        raise UserError(f"{cfg.source}: keys.decryption: is required for the plant daemon")
    choice = kernel_choice(cfg)
    pk = keyfiles.load_public_key(keys.public)
    skd = keyfiles.load_decryption_key(keys.decryption, pk)
    design = config.controller_design(cfg)
    bounds = config.xi_bounds(cfg)
    # An honest ǔ beyond crypto.u_bound_amperes would be a decoding fault in every cycle it occurs,
    # and a held or re-initialised state gives it again: refused here, in one line (analysis.py
    # says which worst |ǔ| is predicted, and why not Σ|Φ_u,j|·b_j over the ξ bounds).
    prediction = predict_u_for_config(cfg, design)
    problem = u_bound_problem(cfg, design, prediction)
    if problem is not None:
        raise UserError(problem)
    log.info("predicted worst honest |ǔ| %.3g A (%s) < crypto.u_bound_amperes %g A", prediction.worst_a, prediction.where,
             cfg.crypto.u_bound_amperes)
    used = matrix.check_overflow(pk.q, design.Phi.tolist(), cfg.crypto.gamma_phi, cfg.crypto.gamma_xi, bounds)
    log.info("overflow check passed: the largest product uses %.3g of q", used)
    # Which arithmetic runs the loop: a stage PC without a compiler runs the pure path, and says so.
    log.info("KHE kernel: %s", kernel.name(choice))
    # The controller's Enc(Φ̄): its digest and γ go into HELLO, so that a plant never runs against a
    # controller serving another encoding (protocol.Hello); and the consistency check pins it.
    try:
        enc_phi = matrix.EncryptedMatrix.load(keys.enc_phi, pk, gamma=cfg.crypto.gamma_phi)
    except ValueError as exc:
        raise UserError(f"{exc} (keys.enc_phi: the plant binds the controller's Enc(Φ̄) in its handshake)") from None
    consistency = None
    if cfg.daemon.consistency_check:
        from khe_stage.daemon.encrypted.consistency import ConsistencyCheck

        consistency = ConsistencyCheck(pk, skd, enc_phi, design.Phi.tolist(), cfg.crypto.gamma_phi)
    if link is None:
        t = cfg.transport
        link = client_class(t.address, protocol.Hello.of(pk, enc_phi), t.max_frame_bytes, tls=TlsSettings.from_config(t.tls))
    if driver is None:
        from khe_stage import drivers

        driver = drivers.create(cfg.driver, period_s=cfg.controller.Ts, watchdog_s=cfg.daemon.watchdog_ms / 1e3,
                                realtime=cfg.daemon.realtime, **({"clock": clock} if clock is not None and cfg.driver.name == "sim" else {}))
    cyclelog = CycleLog(log_path, cfg.daemon.log_rotate_bytes, cfg.daemon.log_keep_files) if log_path else None
    if cfg.daemon.realtime.gc_freeze:
        gc.collect()  # the full collection before the driver opens (realtime.freeze_gc)
    crypto = PlantCrypto(pk, skd, cfg.crypto.gamma_phi, cfg.crypto.gamma_xi, design.Phi.shape[1], choice=choice)
    log.info("KHE products at %d bits: %s", pk.bits, crypto.arith)
    loop = PlantLoop(cfg.daemon, cfg.controller.Ts, driver, crypto, design, Reference.from_config(cfg.reference), bounds,
                     cfg.crypto.u_bound_amperes, link, cyclelog=cyclelog, metrics=metrics, notifier=notifier,
                     consistency=consistency, clock=clock, detection=detection)
    if keys.rotate_s is not None:
        _start_rotation(cfg, loop, design, link, choice)
    return loop, cyclelog


def _start_rotation(cfg: Config, loop: PlantLoop, design, link, choice) -> None:
    """keys.rotate_s: the epoch schedule and its generator process (plant/rotation.py) — only over
    a link that can carry a key; otherwise one line says why, and the configured key set stays."""
    from khe_stage.daemon.plant import rotation

    ok, why = rotation.can_carry_keys(cfg.transport)
    if not ok:
        log.warning("keys.rotate_s is set, but key rotation is off: %s", why)
        return
    if not hasattr(link, "offer_keys"):
        log.warning("keys.rotate_s is set, but key rotation is off: this link (%s) cannot hand over a key set", type(link).__name__)
        return
    loop.rotation = rotation.Rotation(cfg, design, link, choice, consistency=loop.consistency is not None)
