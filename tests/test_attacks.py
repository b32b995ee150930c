"""Detection and localization under every attack path, end to end on the simulated stage."""
import random
import threading

import pytest

from helpers import rows_of, start_controller, write_config
from khe_stage.daemon.ops import config
from khe_stage.daemon.encrypted import engines, matrix as ep
from khe_stage.daemon.control.design import PAPER_PHI
from khe_stage.daemon.khe.keyfiles import load_public_key
from khe_stage.daemon.plant.service import make_plant_loop
from khe_stage.tools.attack import send
from khe_stage.tools.mitm import Mitm
from khe_stage.tools.run_cmd import plant_hooks

HOLD = {"profile": "steps", "steps": [[0.0, 0.02]]}  # settle at 2 cm, then attack


def run(cfg_path, tmp_path, seconds, attack=None, mitm_rules=None, extra_cfg=None, operator=None):
    """Controller process (+ attack interface) and the daemon loop; optional MITM in between.
    ``operator(loop, done)``, if given, runs in a thread beside the loop until ``done`` is set."""
    ctl = start_controller(tmp_path, cfg_path, ["--attack-socket", str(tmp_path / "attack.sock")])
    proxy = None
    try:
        if attack:
            send(tmp_path / "attack.sock", attack)
        cfg = config.load(cfg_path)
        if mitm_rules is not None:
            addr = f"unix:{tmp_path / 'proxy.sock'}"
            proxy = Mitm(addr, cfg.transport.address, mitm_rules, pk=load_public_key(cfg.keys.public)).start()
            cfg = config.replace(cfg, {"transport.address": addr})
        loop, log = make_plant_loop(cfg, tmp_path / "log.csv", **plant_hooks(cfg))
        done = threading.Event()
        beside = threading.Thread(target=operator, args=(loop, done), daemon=True) if operator else None
        try:
            if beside:
                beside.start()
            with loop.driver:
                summary = loop.run(seconds)
        finally:
            done.set()
            if beside:
                beside.join()
            log.close()
    finally:
        if proxy:
            proxy.stop()
        ctl.stop()
    return summary, rows_of(tmp_path / "log.csv"), proxy


def window(rows, t0, t1):
    return [r for r in rows if t0 - 1e-9 <= float(r["t_s"]) < t1 - 1e-9]


@pytest.mark.parametrize("component,lam", [([6, 1, 2], 12), ([5, 5, 2], 2)], ids=["case1", "case2"])
def test_paper_cases_detected_on_the_first_cycle_localized_and_zeroed(tmp_path, keyset, component, lam):
    cfg = write_config(tmp_path, keyset=keyset, reference=HOLD)
    attack = {"cmd": "schedule", "component": component, "lam": lam, "t0_s": 1.5, "t1_s": 2.0, "Ts": 0.01}
    summary, rows, _ = run(cfg, tmp_path, 3.0, attack)
    dets = summary["detections"]
    inside = window(rows, 1.5, 2.0)
    # 0 A through the window (a skipped cycle after an overrun has no row; a loaded host skips many)
    assert inside and all(float(r["u_a"]) == 0.0 for r in inside)
    answered = [r for r in inside if not r["fault"].startswith(("timeout", "lost"))]
    tag = f"{component[0]}.{component[1]}.{component[2]}@eval"
    assert answered and all(r["bottoms"] == tag for r in answered)  # the attacked component, only it
    assert dets and all(d["component"] == component and d["where"] == "eval" for d in dets)
    # detected from the first attacked cycle on, at the latest on the first one that was answered
    # (a slow host may skip the very first, or time it out after its ⊥ report came in)
    # (a skipped cycle after an overrun has no row: then the window's first row is later than 1.5)
    assert 1.5 <= dets[0]["t"] <= float(answered[0]["t_s"])
    assert answered[0] is not inside[0] or dets[0]["t"] == float(inside[0]["t_s"])
    # nothing drives the stage in the window: at 0 A it only slows down (it is at rest at 2 cm
    # unless a busy host zeroed cycles before the window, and then it coasts)
    def speed(a, b):
        return abs(float(b["y_m"]) - float(a["y_m"])) / (float(b["t_s"]) - float(a["t_s"]))

    assert len(inside) >= 4 and speed(*inside[-2:]) <= speed(*inside[:2]) + 1e-4
    after = window(rows, 2.1, 3.0)
    assert any(not r["fault"] for r in after)  # resumed (a slow host still times some out)
    assert not any(r["bottoms"] for r in window(rows, 0, 1.5) + after)  # no false detection


def test_latch_policy_stays_at_zero_after_the_attack(tmp_path, keyset):
    cfg = write_config(tmp_path, keyset=keyset, reference=HOLD, daemon={"on_fault": "latch"})
    attack = {"cmd": "schedule", "component": [6, 1, 2], "lam": 12, "t0_s": 1.0, "t1_s": 1.2, "Ts": 0.01}
    rearmed_at = []

    def operator(loop, done):
        """Re-arms a latch before 0.9 s: a busy host's overrun or time-out latches too, and the
        test is about the latch that the attack sets."""
        while not done.wait(0.005):
            t = loop.now() - getattr(loop, "t_start", float("inf"))
            if t >= 0.9:
                return
            if loop.latched:
                rearmed_at.append(t)
                loop.rearm()

    summary, rows, _ = run(cfg, tmp_path, 2.0, attack, operator=operator)
    # the latch: the first fault after the last clean cycle before the attack (its ⊥ at 1.0 s,
    # or a transient one of a busy host between the operator's last look and the attack)
    last_clean = max((r for r in rows if not r["fault"] and float(r["t_s"]) < 1.0), key=lambda r: int(r["k"]))
    assert float(last_clean["u_a"]) != 0.0  # it was running
    first = next(r for r in rows if r["fault"] and int(r["k"]) > int(last_clean["k"]))
    assert float(first["t_s"]) <= 1.05
    after = [r for r in rows if int(r["k"]) > int(first["k"])]
    assert after and all(float(r["u_a"]) == 0.0 and r["fault"] for r in after)  # never re-enabled by itself
    assert any(r["fault"] == "latched" for r in after)  # (the others: time-outs of a loaded host, 0 A too)
    assert float(after[-1]["t_s"]) > 1.5  # and held long after the attack's window closed
    # every re-arm the operator made was taken: a clean cycle followed it
    for t in rearmed_at:
        assert any(not r["fault"] and float(r["t_s"]) > t for r in rows)


def test_case2_with_detection_ignored_destabilizes_the_stage(tmp_path, keyset):
    cfg = write_config(tmp_path, keyset=keyset, reference=HOLD, experiment={"ignore_detection": True})
    attack = {"cmd": "schedule", "component": [5, 5, 2], "lam": 2, "t0_s": 1.0, "t1_s": 3.0, "Ts": 0.01}
    summary, rows, _ = run(cfg, tmp_path, 3.0, attack)
    before = max(abs(float(r["e_m"])) for r in window(rows, 0.8, 1.0))
    during = [r for r in window(rows, 1.0, 3.0)]
    worst = max(abs(float(r["e_m"])) for r in during)
    assert worst > 20 * max(before, 1e-4)  # it runs away ...
    assert any(r["fault"].startswith("bounds") for r in during)  # ... until the bounds stop it (the E-stop)
    assert summary["detections"] and all(d["component"] == [5, 5, 2] for d in summary["detections"])


def test_case1_with_detection_ignored_degrades_but_stays_stable(tmp_path, keyset):
    cfg = write_config(tmp_path, keyset=keyset, reference={"profile": "steps", "steps": [[0.0, 0.02], [1.5, 0.04]]},
                       experiment={"ignore_detection": True})
    attack = {"cmd": "schedule", "component": [6, 1, 2], "lam": 12, "t0_s": 1.0, "t1_s": 3.0, "Ts": 0.01}
    summary, rows, _ = run(cfg, tmp_path, 3.0, attack)
    during = window(rows, 1.0, 3.0)
    assert not any(r["fault"].startswith("bounds") for r in during)
    # every cycle that was answered in time actuated what the falsified products decrypt to
    answered = [r for r in during if not r["fault"]]
    assert answered and all(r["ignored"] == "1" and float(r["u_a"]) != 0.0 for r in answered)
    measured = [float(r["e_m"]) for r in rows if r["e_m"] != "nan"]
    assert max(abs(e) for e in measured) < 0.05  # no run-away (case 2 grows 20× and trips the bounds)
    # Still tracks, if worse: measurable only where the loop actuated.  On a host slowed to a
    # third of its speed 72 % of the cycles timed out and the stage stood still (0.017 m short).
    last = window(rows, 2.0, 3.0)
    if sum(1 for r in last if not r["fault"]) >= 0.8 * len(last):
        assert abs(measured[-1]) < 0.01


def test_every_component_and_several_lambdas_is_detected_and_named(keyset):
    pk, skd, skh = keyset
    enc_phi = ep.encrypt_matrix(pk, PAPER_PHI, 10**15)
    plant = engines.PlantCrypto(pk, skd, 10**15, 10**16, 7)
    engine = engines.ControllerEngine(pk, skh, ep.EncryptedMatrix([[list(p) for p in r] for r in enc_phi.cts], enc_phi.gamma, enc_phi.fingerprint))
    rng = random.Random(5)
    xi = [0.01, -0.002, 0.02, 0.001, 0.03, 0.02, 0.019]
    found = 0
    for i in range(6):
        for j in range(7):
            for t in range(2):
                original = engine.phi[i][j][t]
                for lam in (2, 12, rng.randrange(2, pk.p - 1)):
                    engine.phi[i][j][t] = original._replace(eps=original.eps * lam % pk.p)
                    vxi = engine.verify_xi(plant.encrypt_xi(xi))
                    res = plant.dec_plus({r: engine.evaluate_row(r, vxi) for r in range(6)})
                    assert res.bottoms == [(i + 1, j + 1, t + 1, "eval")]
                    found += 1
                engine.phi[i][j][t] = original
    vxi = engine.verify_xi(plant.encrypt_xi(xi))
    assert plant.dec_plus({r: engine.evaluate_row(r, vxi) for r in range(6)}).ok and found == 84 * 3


def test_signal_falsification_on_the_wire_xi_by_eval_psi_by_dec(tmp_path, keyset):
    cfg = write_config(tmp_path, keyset=keyset, reference=HOLD)
    # 30 attacked cycles each: on a slowed host all 10 of an earlier 0.1 s window timed out.
    rules = [{"kind": "xi_eps", "component": [7, 2], "lam": 4, "t0_s": 1.0, "t1_s": 1.3},
             {"kind": "psi_eps", "component": [6, 7, 1], "lam": 4, "t0_s": 1.5, "t1_s": 1.8}]
    summary, rows, proxy = run(cfg, tmp_path, 2.2, mitm_rules=rules)
    # Every attacked cycle writes 0 A; each one that got its reply names exactly the right
    # components (a cycle lost to a timeout on this shared machine names none, and is 0 A too).
    xi_hits = window(rows, 1.0, 1.3)
    assert all(float(r["u_a"]) == 0.0 for r in xi_hits)
    named = [r for r in xi_hits if not r["fault"].startswith(("timeout", "lost"))]
    assert named and all(set(r["bottoms"].split()) == {f"{i}.7.2@eval" for i in range(1, 7)} for r in named)
    psi_hits = window(rows, 1.5, 1.8)
    assert all(float(r["u_a"]) == 0.0 for r in psi_hits)
    named = [r for r in psi_hits if not r["fault"].startswith(("timeout", "lost"))]
    assert named and all(r["bottoms"] == "6.7.1@dec" for r in named), [(r["k"], r["fault"], r["bottoms"]) for r in psi_hits]
    assert {d["where"] for d in summary["detections"]} == {"eval", "dec"}
    assert not any(r["bottoms"] for r in window(rows, 0, 1.0) + window(rows, 1.3, 1.5) + window(rows, 1.8, 2.2))  # no false ⊥


def test_dropped_replies_give_zero_current(tmp_path, keyset):
    cfg = write_config(tmp_path, keyset=keyset, reference=HOLD)
    summary, rows, _ = run(cfg, tmp_path, 1.5, mitm_rules=[{"kind": "drop", "t0_s": 1.0, "t1_s": 1.05}])
    hit = window(rows, 1.0, 1.05)
    assert hit and all(float(r["u_a"]) == 0.0 and r["fault"].startswith("timeout") for r in hit)


def test_replay_and_substitution_pass_khe_but_not_the_consistency_check(tmp_path, keyset):
    # Without the check: a replayed reply and a substituted Φ component go unnoticed by KHE.
    ref = {"profile": "steps", "steps": [[0.0, 0.0], [0.5, 0.03]]}
    # Windows of 20 cycles: a busy host times some cycles out, and a timed-out cycle shows nothing.
    replay = [{"kind": "replay", "source_cycle": 60, "t0_s": 1.0, "t1_s": 1.2},
              # a fresh, validly tagged Enc(ȳ²) of another position, made with the public key alone
              {"kind": "xi_replace", "component": [7, 2], "value": 0.5, "gamma_xi": 1e16, "t0_s": 0.6, "t1_s": 0.8}]
    substitute = {"cmd": "substitute", "component": [6, 7, 2], "value": -30.0, "gamma_phi": 1e15, "t0_s": 1.5, "t1_s": 1.7, "Ts": 0.01}
    plain_dir = tmp_path / "plain"
    plain_dir.mkdir()
    cfg = write_config(plain_dir, keyset=keyset, reference=ref)
    summary, rows, proxy = run(cfg, plain_dir, 2.0, substitute, replay)
    assert {"replay", "xi_replace"} <= {kind for _, kind in proxy.applied}
    assert summary["detections"] == []  # KHE alone sees nothing
    checked_dir = tmp_path / "checked"
    checked_dir.mkdir()
    cfg = write_config(checked_dir, keyset=keyset, reference=ref, daemon={"consistency_check": True})
    summary, rows, _ = run(cfg, checked_dir, 2.0, substitute, replay)
    def caught(rs, test):
        answered = [r for r in rs if not r["fault"].startswith(("timeout", "lost"))]  # a timeout is 0 A anyway
        return rs and all(float(r["u_a"]) == 0.0 for r in rs) and answered and all(test(r) for r in answered)

    assert caught(window(rows, 0.6, 0.8), lambda r: r["fault"] == "consistency" and ".7.2@consistency" in r["bottoms"])
    assert caught(window(rows, 1.0, 1.2), lambda r: r["fault"] == "consistency")
    assert caught(window(rows, 1.5, 1.7), lambda r: "6.7.2@consistency" in r["bottoms"])
    assert not any(r["fault"] == "consistency" or r["bottoms"] for r in window(rows, 0.1, 0.6) + window(rows, 0.85, 1.0) + window(rows, 1.75, 2.0))


def test_attack_free_soak_has_no_false_detection(keyset):
    import virtual as simulate

    cfg = config.load(write_config.__globals__["CONFIG"] / "sim-dob-pid.yaml")
    cfg = config.replace(cfg, {"reference.duration_s": 30.0})
    out = simulate.simulate(cfg, encrypted=True, keyset=keyset)  # raises on any ⊥
    assert len(out["y_m"]) == 3000
