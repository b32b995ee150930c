"""The optimised engines of the encrypted controller: one per side, proven equal to the oracle.

`ControllerEngine` (controller side: pk, sk_h and Enc(Φ̄), never sk_d) evaluates
Enc(Ψ̄_ij^θ) = Eval(Enc(Φ̄_ij^θ), Enc(ξ̄_j^θ)); `PlantCrypto` (plant side, sk_d) encrypts ξ̄ and
runs Dec+.  Both use `khe.kernel.make` (the compiled kernel, or `khe.fast` where it is not built); `encrypted.matrix` holds the textbook oracle they are tested
against (tests/test_encrypted_product.py).
"""
from __future__ import annotations

from typing import Sequence

from khe_stage.daemon.encrypted import encoder
from khe_stage.daemon.encrypted.matrix import DecPlusResult, EncryptedMatrix
from khe_stage.daemon.khe import kernel
from khe_stage.daemon.khe.fast import Prepared
from khe_stage.daemon.khe.types import BOTTOM, HomomorphicKey, DecryptionKey, PublicKey
from khe_stage.daemon.encrypted.component import Where


# ---- the controller's engine (sk_h, no sk_d) -------------------------------------------------
class ControllerEngine:
    """Evaluates Enc(Ψ̄) = Eval(Enc(Φ̄), Enc(ξ̄)) every period with the optimised path.

    Holds Enc(Φ̄), pk and sk_h only.  Each Enc(Φ̄) component is verified once and re-verified
    only when its bytes change (so a falsified component is caught on the first Eval after the
    change); the randomizers and the Φ-side multiplications of the next period are prepared by
    `refill()` in idle time.
    """

    def __init__(self, pk: PublicKey, skh: HomomorphicKey, enc_phi: EncryptedMatrix, choice: kernel.Choice = kernel.AUTO):
        if enc_phi.fingerprint != pk.fingerprint():
            raise ValueError("Enc(Φ̄) was made under another key set")
        self.pk, self.skh = pk, skh
        self.khe = kernel.make(pk, skh=skh, choice=choice)
        self.phi = enc_phi.cts  # mutable on purpose: the attack test interface writes here
        self.m, self.n = enc_phi.shape
        self._verified = [[[None, None] for _ in range(self.n)] for _ in range(self.m)]
        self._prepared: list = [[[None, None] for _ in range(self.n)] for _ in range(self.m)]
        # By row, the rows after the first go together in one part where the kernel batches
        # (`_row_parts`); False keeps one row per part (experiments that script single rows).
        self.group_rows = self.khe.batch_width > 1

    def verified_phi(self, i: int, j: int, t: int):
        """Verified(Enc(Φ̄_ij^θ)) or ⊥, re-verifying only if the component's bytes changed."""
        cur = self.phi[i][j][t]
        v = self._verified[i][j][t]
        if v is None or v[0] is not cur and v[0] != cur:
            v = (cur, self.khe.verify(cur))
            self._verified[i][j][t] = v
        return v[1]

    def refill(self, budget: int | None = None) -> bool:
        """Offline: a prepared (randomized, Φ-folded) Eval for every component lacking one, or
        for at most ``budget`` of them.  Returns True when nothing is left to prepare."""
        todo = []
        for i in range(self.m):
            for j in range(self.n):
                for t in range(2):
                    if self._prepared[i][j][t] is None:
                        vp = self.verified_phi(i, j, t)
                        if vp is BOTTOM:
                            continue  # a falsified component has nothing to prepare (and must not spin)
                        todo.append((i, j, t, vp))
        finished = budget is None or len(todo) <= budget
        if not finished:
            todo = todo[: max(0, budget)]
        for (i, j, t, _vp), prep in zip(todo, self.khe.prepare_many([vp for *_ijt, vp in todo])):
            self._prepared[i][j][t] = prep
        return finished

    def verify_xi(self, enc_xi) -> list:
        """Verified(Enc(ξ̄_j^θ)) or ⊥ for each given pair: once per request, whatever the number of rows."""
        flat = self.khe.verify_many([c for pair in enc_xi for c in pair])
        return [flat[2 * q : 2 * q + 2] for q in range(len(enc_xi))]

    def evaluate(self, rows, vxi, cols=None) -> dict:
        """{i: [(Enc(Ψ̄_ij^1), Enc(Ψ̄_ij^2)) or ⊥ each]} for the rows ``rows`` (0-based) and the
        columns ``cols`` (default: all), given verified ξ̄ for those columns in that order.  The
        Evals run as one batch (`eval_prepared_many`)."""
        out, jobs, slots = {}, [], []
        for i in rows:
            row = out[i] = []
            for q, j in enumerate(range(self.n) if cols is None else cols):
                pair = [BOTTOM, BOTTOM]
                for t in range(2):
                    vx = vxi[q][t]
                    vp = self.verified_phi(i, j, t)
                    if vx is BOTTOM or vp is BOTTOM:
                        continue
                    prep: Prepared | None = self._prepared[i][j][t]
                    self._prepared[i][j][t] = None  # a randomizer is used once
                    if prep is None or prep.source is not vp.c:
                        prep = self.khe.prepare_many([vp])[0]
                    jobs.append((prep, vx))
                    slots.append((pair, t))
                row.append(pair)
        for (pair, t), c in zip(slots, self.khe.eval_prepared_many(jobs)):
            pair[t] = c
        return {i: [tuple(pair) for pair in row] for i, row in out.items()}

    def evaluate_row(self, i: int, vxi, cols=None) -> list:
        """`evaluate` for one row: [(Enc(Ψ̄_ij^1), Enc(Ψ̄_ij^2)) or ⊥ each]."""
        return self.evaluate([i], vxi, cols)[i]

    def answer(self, rows: list[int], cols: list[int], enc_xi, by_column: bool = False):
        """The reply to one request, part by part: yields (part, last, eval_bottoms, {i: row})
        for each requested row in the requested order (u row first), or with
        ``by_column`` for each requested column, {i: [its one pair]} over the requested rows.

        By row, ``eval_bottoms`` lists every component (i, j, θ), 1-based, of the requested
        columns and *all* rows for which Eval returns ⊥; it goes into every part, so the plant
        knows of any ⊥ before it actuates; the rows go one per part, or u alone and the rest
        together (`_row_parts`).  By column, the columns' ξ are verified a group at a time just
        before the group's first products (the first part waits for one group's verification,
        not all), and the list covers the columns sent so far."""
        if by_column:
            yield from self._answer_by_column(rows, cols, enc_xi)
            return
        vxi = self.verify_xi(enc_xi)
        bottoms = [
            (i + 1, j + 1, t + 1)
            for i in range(self.m)
            for q, j in enumerate(cols)
            for t in range(2)
            if vxi[q][t] is BOTTOM or self.verified_phi(i, j, t) is BOTTOM
        ]
        groups = self._row_parts(rows)
        for part, group in enumerate(groups):
            yield part, part == len(groups) - 1, bottoms, self.evaluate(group, vxi, cols)

    def _row_parts(self, rows: list[int]) -> list[list[int]]:
        """The rows of each part, by row: the first requested row (u) always alone, so that the
        plant actuates as soon as it can; with `group_rows` (where the kernel batches: the IFMA
        lanes) the other rows together in one part, whose products then fill the lanes on both
        sides instead of paying a part's round trip each."""
        if not self.group_rows or len(rows) <= 2:
            return [[i] for i in rows]
        return [rows[:1], rows[1:]]

    def _answer_by_column(self, rows: list[int], cols: list[int], enc_xi):
        # Columns are verified a group at a time, just before the first of them is evaluated:
        # one column's two ciphertexts on a scalar kernel, a vector's worth on the lanes.
        per = max(1, self.khe.batch_width // 2)
        bottoms, vxi = [], []
        for part, j in enumerate(cols):
            if part == len(vxi):
                vxi += self.verify_xi(enc_xi[part : part + per])
            vx = vxi[part : part + 1]
            bottoms = bottoms + [(i + 1, j + 1, t + 1) for i in range(self.m) for t in range(2)
                                 if vx[0][t] is BOTTOM or self.verified_phi(i, j, t) is BOTTOM]
            out = self.evaluate(rows, vx, [j])
            yield part, part == len(cols) - 1, bottoms, out

# ---- the plant's side (sk_d) -----------------------------------------------------------------
class PlantCrypto:
    """Enc(ξ̄) and Dec+ for the plant, with Enc's randomizers precomputed in idle time."""

    def __init__(self, pk: PublicKey, skd: DecryptionKey, gamma_phi, gamma_xi, n_xi: int,
                 choice: kernel.Choice = kernel.AUTO):
        self.pk, self.skd = pk, skd
        self.khe = kernel.make(pk, skd=skd, choice=choice)
        self.kernel_name = kernel.name(choice)  # for the run's summary
        self.arith = self.khe.arith  # which products this key length gets: "auto" made definite
        self.gamma_xi = encoder.as_gain(gamma_xi)
        self.gamma_psi = encoder.as_gain(gamma_phi) * self.gamma_xi
        self.n_xi = n_xi
        self._pool: list = []

    def refill(self) -> None:
        """Offline: randomizers for the next period's 2·n Enc."""
        need = 2 * self.n_xi - len(self._pool)
        if need > 0:
            self._pool.extend(self.khe.randomizers(need))

    def encrypt_xi(self, xi: Sequence[float]) -> list:
        """[(Enc(ξ̄_j^1), Enc(ξ̄_j^2))] for the given ξ components (all of ξ, or a subset)."""
        if len(self._pool) < 2 * len(xi):
            self.refill()
        out = []
        self.last_plain = []  # ξ̄ as encoded, for the optional plant-side consistency check
        for x in xi:
            m1, m2 = encoder.ecd(float(x), self.gamma_xi, self.pk.p)
            self.last_plain.append((m1, m2))
            out.append((self.khe.enc(m1, self._pool.pop()), self.khe.enc(m2, self._pool.pop())))
        return out

    def value(self, acc: int) -> float:
        """ψ̌ from an exact accumulator Σ (ζ/3)_L z: acc / (γΦ γξ), correctly rounded."""
        return acc * self.gamma_psi.denominator / self.gamma_psi.numerator

    def dec_plus(self, rows: dict, cols=None) -> DecPlusResult:
        """Dec+ of {i: [(ct1, ct2) or ⊥ each, over the columns ``cols`` (default all)]}:
        one batched Dec for all given rows.  Partial sums over column subsets add exactly
        (`DecPlusResult.acc`).

        The oracle's `matrix.sum_row`, written out for the loop: it runs for every reply part,
        and its generic form (a generator and a `Where` pair per product, a call per row) was
        ~0.1 ms of Python per 12-ciphertext part.  tests/test_encrypted_product.py proves the
        two equal, ⊥ and decoding failures included."""
        order = list(rows)
        flat = [None if c is BOTTOM else c for i in order for pair in rows[i] for c in pair]
        plains = self.khe.dec_many(flat)
        result = DecPlusResult()
        put, bottoms = result.plains.__setitem__, result.bottoms
        p, num, den = self.pk.p, self.gamma_psi.numerator, self.gamma_psi.denominator
        k = 0
        for i in order:
            acc, failed = 0, False
            for q, (c1, c2) in enumerate(rows[i]):
                j = q if cols is None else cols[q]
                m1, m2 = plains[k], plains[k + 1]
                k += 2
                put((i, j, 0), m1)
                put((i, j, 1), m2)
                if m1 is BOTTOM or m2 is BOTTOM:
                    failed = True
                    if m1 is BOTTOM:
                        bottoms.append((i + 1, j + 1, 1, Where.EVAL if c1 is BOTTOM else Where.DEC))
                    if m2 is BOTTOM:
                        bottoms.append((i + 1, j + 1, 2, Where.EVAL if c2 is BOTTOM else Where.DEC))
                    continue
                try:
                    acc += encoder.signed_magnitude(int(m1), int(m2), p)
                except encoder.DecodeError:
                    failed = True
                    bottoms.append((i + 1, j + 1, 1, Where.DECODE))
            result.acc[i] = None if failed else acc
            result.values[i] = None if failed else acc * den / num
        return result
