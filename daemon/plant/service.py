"""Assembling the plant daemon from a validated config: keys, Φ, bounds, driver, log."""
from __future__ import annotations

import logging

from khe_stage.daemon.encrypted import encoder
from khe_stage.daemon.net import protocol
from khe_stage.daemon.ops import config
from khe_stage.daemon.encrypted import matrix as encrypted_product
from khe_stage.daemon.khe import keyfiles
from khe_stage.daemon.ops.cyclelog import CycleLog
from khe_stage.daemon.errors import UserError
from khe_stage.daemon.plant.loop import PlantLoop
from khe_stage.daemon.control import analysis
from khe_stage.daemon.control.reference import Reference

log = logging.getLogger("khe_stage.daemon")


def make_plant_loop(cfg: dict, log_path=None, metrics=None, notifier=None, driver=None, link=None, clock=None,
                    detection=None) -> tuple[PlantLoop, CycleLog | None]:
    """The loop of a validated config; ``driver``, ``link``, ``clock`` and ``detection`` replace the
    configured ones (tests, virtual time, the experiment-only 'detection ignored' policy)."""
    keys = cfg["keys"]
    if not keys.get("decryption"):
        raise UserError(f"{cfg.get('_source', 'config')}: keys.decryption: is required for the plant daemon")
    pk = keyfiles.load_public_key(keys["public"])
    skd = keyfiles.load_decryption_key(keys["decryption"], pk)
    design = config.controller_design(cfg)
    bounds = config.xi_bounds(cfg)
    # An honest ǔ beyond crypto.u_bound_amperes would be a decoding fault in every cycle it occurs,
    # and a held or re-initialised state gives it again: refused here, in one line (analysis.py
    # says which worst |ǔ| is predicted, and why not Σ|Φ_u,j|·b_j over the ξ bounds).
    prediction = analysis.predict_u_for_config(cfg, design)
    problem = analysis.u_bound_problem(cfg, design, prediction)
    if problem is not None:
        raise UserError(problem)
    log.info("predicted worst honest |ǔ| %.3g A (%s) < crypto.u_bound_amperes %g A", prediction.worst_a, prediction.where,
             cfg["crypto"]["u_bound_amperes"])
    used = encrypted_product.check_overflow(pk.q, design.Phi.tolist(), cfg["crypto"]["gamma_phi"], cfg["crypto"]["gamma_xi"], bounds)
    log.info("overflow check passed: the largest product uses %.3g of q", used)
    from khe_stage.daemon.khe import kernel

    # Which arithmetic runs the loop: a stage PC without a compiler runs the pure path, and says so.
    log.info("KHE kernel: %s", kernel.name())
    # The controller's Enc(Φ̄): its digest and γ go into HELLO, so that a plant never runs against a
    # controller serving another encoding (protocol.Hello); and the consistency check pins it.
    try:
        enc_phi = encrypted_product.EncryptedMatrix.load(keys["enc_phi"], pk)
    except ValueError as exc:
        raise UserError(f"{exc} (keys.enc_phi: the plant binds the controller's Enc(Φ̄) in its handshake)") from None
    gamma_phi = encoder.as_gain(cfg["crypto"]["gamma_phi"])
    if enc_phi.gamma != gamma_phi:
        raise UserError(f"{keys['enc_phi']}: Enc(Φ̄) was made with γΦ = {enc_phi.gamma}, but crypto.gamma_phi is {gamma_phi}")
    consistency = None
    if cfg["daemon"]["consistency_check"]:
        from khe_stage.daemon.encrypted.consistency import ConsistencyCheck

        consistency = ConsistencyCheck(pk, skd, enc_phi, design.Phi.tolist(), gamma_phi)
    if driver is None:
        from khe_stage import drivers

        driver = drivers.create(cfg["driver"], period_s=cfg["controller"]["Ts"], watchdog_s=cfg["daemon"]["watchdog_ms"] / 1e3,
                                realtime=cfg["daemon"]["realtime"],
                                **({"clock": clock} if clock is not None and cfg["driver"]["name"] == "sim" else {}))
    cyclelog = CycleLog(log_path, cfg["daemon"]["log_rotate_bytes"], cfg["daemon"]["log_keep_files"]) if log_path else None
    if cfg["daemon"]["realtime"]["gc_freeze"]:
        import gc

        gc.collect()  # the full collection before the driver opens (realtime.freeze_gc)
    loop = PlantLoop(cfg, driver, pk, skd, design, Reference.from_config(cfg["reference"]), bounds,
                     cyclelog=cyclelog, metrics=metrics, notifier=notifier, consistency=consistency, link=link, clock=clock,
                     hello=protocol.Hello.of(pk, enc_phi),
                     detection=detection)
    return loop, cyclelog
