"""Weeks of uptime: the loop's memory does not grow with the number of cycles."""
import gc
import tracemalloc

from helpers import run_virtual, virtual_loop


class MemoryProbe:
    """Stands in for the metrics object: the loop calls it once per cycle; it notes the traced
    memory at the given cycles."""

    def __init__(self, at):
        self.at, self.seen = set(at), {}

    def cycle_done(self, rec):
        if rec.k in self.at:
            gc.collect()
            self.seen[rec.k] = tracemalloc.get_traced_memory()[0]

    def overrun(self, *args, **kw):
        pass

    def __getattr__(self, name):  # any other metric the loop updates
        return lambda *a, **kw: None


def test_memory_after_n_and_10n_cycles_differs_by_a_small_fixed_amount(tmp_path, small_keyset):
    n = 150
    loop, log, _, _ = virtual_loop(tmp_path, small_keyset, log=True,
                                   crypto={"gamma_phi": 1e4, "gamma_xi": 1e4, "u_bound_amperes": 10.0})
    probe = MemoryProbe({n, 10 * n})
    loop.metrics = probe
    tracemalloc.start()
    try:
        summary = run_virtual(loop, log, 10 * n * 0.01 + 0.05)
    finally:
        tracemalloc.stop()
    assert summary["cycles"] > 10 * n
    growth = probe.seen[10 * n] - probe.seen[n]
    # 1350 more cycles: a list of records or of rows would be ~1.5 kB each (2 MB); what is left is
    # noise (caches, the log writer's buffer), well under 100 kB
    assert growth < 100_000, growth
