"""The simulated stage obeys the physics it claims."""
import math

import pytest

from khe_stage.drivers.scaling import CurrentScale, Unwrap32, signed32
from khe_stage.drivers.sim import SimDriver
from khe_stage.drivers.stage_model import StageModel, StageParams


def frictionless(**kw):
    return StageParams(coulomb_friction_amperes=0.0, static_friction_amperes=0.0, **kw)


def test_steady_state_velocity_under_constant_current():
    st = StageModel(frictionless())
    st.set_current(0.7)  # the paper's identification step
    st.advance(1.0)  # ≫ 1/a
    assert st.v == pytest.approx(28.288 / 34 * 0.7, rel=1e-6)


def test_coulomb_friction_lowers_the_steady_velocity():
    st = StageModel(StageParams(coulomb_friction_amperes=0.1, static_friction_amperes=0.1))
    st.set_current(0.7)
    st.advance(1.0)
    assert st.v == pytest.approx(28.288 / 34 * 0.6, rel=1e-6)


def test_static_friction_holds_the_stage_under_small_current():
    st = StageModel(StageParams(coulomb_friction_amperes=0.02, static_friction_amperes=0.03))
    st.set_current(0.029)
    st.advance(2.0)
    assert st.x == 0.0 and st.v == 0.0
    st.set_current(-0.031)
    st.advance(0.1)
    assert st.x < 0


def test_friction_stops_a_coasting_stage_without_reversing():
    st = StageModel(StageParams(coulomb_friction_amperes=0.05, static_friction_amperes=0.06))
    st.set_current(1.0)
    st.advance(0.2)
    x_moving = st.x
    st.set_current(0.0)
    st.advance(1.0)
    assert st.v == 0.0 and st.x >= x_moving  # it stopped; it never ran backwards


def test_end_stop():
    st = StageModel(frictionless(travel_m=0.2))
    st.set_current(3.0)
    st.advance(2.0)
    assert st.x == pytest.approx(0.1) and st.v == 0.0 and st.at_end_stop
    st.set_current(-1.0)
    st.advance(0.05)
    assert st.x < 0.1 and not st.at_end_stop


def test_load_disturbance_pushes_at_zero_current():
    st = StageModel(frictionless(load_disturbance_amperes=0.2))
    st.advance(1.0)
    assert st.v == pytest.approx(-28.288 / 34 * 0.2, rel=1e-6)


def test_amplifier_current_limit():
    st = StageModel(frictionless(max_current_amperes=1.0))
    st.set_current(5.0)
    assert st.current == 1.0


def test_encoder_quantization_steps():
    st = StageModel(frictionless())
    q = st.metres_per_count()
    assert q == pytest.approx(0.010 / 67108864)
    st.x = 2.4 * q
    assert st.counts() == 2
    st.x = 2.6 * q
    assert st.counts() == 3


def test_da_code_quantization_and_range():
    cs = CurrentScale(amperes_per_volt=0.45, range_volts=10.0, bits=16)
    assert cs.code(0.0) in (32767, 32768)
    assert cs.code(100.0) == 65535 and cs.code(-100.0) == 0  # clamped to ±10 V
    step = 20.0 / 65535 * 0.45
    assert abs(cs.amperes_of_code(cs.code(0.123)) - 0.123) <= step / 2 + 1e-12


def test_counter_wraps_and_unwraps():
    assert signed32(0xFFFFFFFF) == -1 and signed32(0x7FFFFFFF) == 2**31 - 1
    u = Unwrap32()
    seq = [2**31 - 10, 2**31 + 5, 2**32 - 3, 2**32 + 100, 2**32 + 2**30, 2**32 + 10]
    out = [u.update(v & 0xFFFFFFFF) for v in seq]
    assert out == seq  # every step is below 2^31 counts, so the count is recovered exactly


def test_sim_driver_in_virtual_time_moves_like_the_model():
    t = [0.0]
    drv = SimDriver(frictionless(), clock=lambda: t[0])
    with drv:
        drv.enable()
        drv.write_current_a(0.7)
        for _ in range(100):  # read every period, as the loop does (the counter wraps every 0.32 m)
            t[0] += 0.01
            x = drv.read_position_m()
    ref = StageModel(frictionless())
    ref.set_current(CurrentScale(0.45).amperes_of_code(CurrentScale(0.45).code(0.7)))
    ref.advance(1.0)
    assert x == pytest.approx(ref.x, abs=2e-10)  # one encoder count
    assert drv.last_current_a == 0.0  # closed: zero current


def test_sim_driver_position_passes_through_a_wrapping_counter():
    t = [0.0]
    p = frictionless(counts_per_rev=2**20, lead_m=0.001, travel_m=100.0)  # 2^31 counts ≈ 2 m
    drv = SimDriver(p, clock=lambda: t[0])
    with drv:
        drv.enable()
        drv.write_current_a(3.0)
        xs = []
        for _ in range(300):
            t[0] += 0.01
            xs.append(drv.read_position_m())
    assert xs[-1] > 2.5 and all(b >= a for a, b in zip(xs, xs[1:]))  # beyond 2^31 counts, no jump
    assert math.isclose(xs[-1], drv.stage.x, abs_tol=1e-9)


def test_advance_to_runs_the_stage_on_an_external_clock():
    st, ref = StageModel(frictionless()), StageModel(frictionless())
    st.set_current(0.5)
    ref.set_current(0.5)
    st.advance_to(100.0)  # the first reading only starts the clock
    assert st.x == 0.0
    for now in (100.25, 100.5, 100.5, 100.4, 101.0):  # a repeated or earlier reading moves nothing
        st.advance_to(now)
    ref.advance(1.0)
    assert st.x == pytest.approx(ref.x) and st.v == pytest.approx(ref.v)
