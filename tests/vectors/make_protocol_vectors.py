"""Writes protocol_v3.json: frozen vectors of the wire protocol, version 3 (run once; never on CI).

    python tests/vectors/make_protocol_vectors.py > tests/vectors/protocol_v3.json

A second throwaway key set (112-bit, W = 14; the first is khe_v1.json's, W = 15), the conventional
PID's Φ (3×4, config/sim-pid.yaml) encrypted with fixed ω as the Enc(Φ̄) file writes it, the exact
`phi_digest` input and digest, a HELLO / HELLO_OK / EVAL / EVAL_PART exchange of two cycles (a
pre-evaluation by column, a y column by row, and a y column whose Enc(ȳ²) was tampered with, so
that Eval returns ⊥), each product's plaintext, and frames a controller must refuse, with the
code, the seq of the ERROR and whether the connection is closed.  `test_protocol_vectors.py`
checks the codec, the digest and a live controller against the file.
"""
import json
import struct
import sys
from pathlib import Path

from khe_stage.daemon.encrypted import encoder
from khe_stage.daemon.control.design import default_xi_bounds
from khe_stage.daemon.encrypted.matrix import EncryptedMatrix, check_overflow
from khe_stage.daemon.khe import keyfiles, textbook
from khe_stage.daemon.khe.types import BOTTOM, Ciphertext
from khe_stage.daemon.net import protocol
from khe_stage.daemon.ops import config

REPO = Path(__file__).resolve().parents[2]


def main():
    pk, skd, skh = textbook.gen(112)
    w, q = pk.width, pk.q
    key_files = {"pk.json": keyfiles._hexdoc("public", pk.fingerprint(), pk, keyfiles._PK_FIELDS),
                 "skd.json": dict(keyfiles._hexdoc("decryption", pk.fingerprint(), skd, keyfiles._SKD_FIELDS), alpha=format(skd.alpha, "x")),
                 "skh.json": keyfiles._hexdoc("homomorphic", pk.fingerprint(), skh, keyfiles._SKH_FIELDS)}
    cfg = config.load(REPO / "config" / "sim-pid.yaml")
    Phi = config.controller_design(cfg).Phi.tolist()
    gphi, gxi = encoder.as_gain(cfg.crypto.gamma_phi), encoder.as_gain(cfg.crypto.gamma_xi)
    m, n = len(Phi), len(Phi[0])
    check_overflow(pk.q, Phi, gphi, gxi, cfg.crypto.xi_bounds or default_xi_bounds("pid"))  # no product wraps around q
    omega = iter((0x9E3779B97F4A7C15 * k + 0x1234567) % (q - 1) + 1 for k in range(1, 10_000))
    cts = [[tuple(textbook.enc(pk, v, next(omega)) for v in encoder.ecd(float(x), gphi, pk.p)) for x in row] for row in Phi]
    enc_phi = EncryptedMatrix(cts, gphi, pk.fingerprint())
    tmp = Path("/tmp/khe-stage-protocol-vectors.json")
    enc_phi.save(tmp)
    enc_phi_file = tmp.read_text()
    tmp.unlink()
    digest_input = (protocol.PHI_DIGEST_DOMAIN + str(gphi).encode("ascii") + b"\0" + bytes([m, n])
                    + b"".join(protocol.pack_ct(c, w) for row in cts for pair in row for c in pair))
    hello = protocol.Hello.of(pk, enc_phi)
    assert protocol.phi_digest(enc_phi, w) == __import__("hashlib").sha256(digest_input).digest() == hello.phi_digest
    first_cycle = 1000
    plant_hello = protocol.Hello(hello.width, m, n, hello.fingerprint, hello.phi_digest, hello.gamma_phi, first_cycle)

    def enc_xi(values, tamper=None):
        out = []
        for q_, x in enumerate(values):
            pair = [textbook.enc(pk, v, next(omega)) for v in encoder.ecd(float(x), gxi, pk.p)]
            if tamper is not None and tamper[0] == q_:
                c = pair[tamper[1]]
                pair[tamper[1]] = Ciphertext(c.x0, c.x1, c.eps, c.pi_hat, bytes(c.eta[:-1]) + bytes([c.eta[-1] ^ 1]))
            out.append(tuple(pair))
        return out

    def product(i, j, t, xi_ct):
        e = textbook.eval_(pk, skh, cts[i][j][t], xi_ct, next(omega))
        return e

    def hexct(c):
        return None if c is BOTTOM else protocol.pack_ct(c, w).hex()

    exchanges = []
    xi_values = {0: 0.001, 1: -0.002, 2: 0.01, 3: 0.0095}  # e(t−1), w(t−1), r(t), y(t)
    psi_products = {}
    for seq, rows, cols, by_column, tamper in ((8, [2, 0, 1], [0, 1, 2], True, None),
                                               (9, [2, 0, 1], [3], False, None),
                                               (11, [2, 0, 1], [3], False, (0, 1))):
        xi = enc_xi([xi_values[j] for j in cols], tamper)
        eval_frame = protocol.frame(protocol.EVAL, seq, protocol.pack_eval(rows, cols, xi, w, by_column))
        parts, plain = [], {}
        bottoms = []
        if by_column:
            for part, j in enumerate(cols):
                pairs = {i: [tuple(product(i, j, t, xi[part][t]) for t in range(2))] for i in rows}
                bottoms = bottoms + [(i + 1, j + 1, t + 1) for i in range(m) for t in range(2) if pairs[i][0][t] is BOTTOM]  # all rows asked
                parts.append((part, part == len(cols) - 1, list(bottoms), pairs))
                for i, ((a, b),) in pairs.items():
                    plain[(i, j)] = (a, b)
        else:
            allpairs = {i: [tuple(product(i, j, t, xi[q_][t]) for t in range(2)) for q_, j in enumerate(cols)] for i in range(m)}
            bottoms = [(i + 1, j + 1, t + 1) for i in range(m) for q_, j in enumerate(cols) for t in range(2) if allpairs[i][q_][t] is BOTTOM]
            for part, i in enumerate(rows):
                parts.append((part, part == len(rows) - 1, bottoms, {i: allpairs[i]}))
                for q_, j in enumerate(cols):
                    plain[(i, j)] = allpairs[i][q_]
        frames = [protocol.frame(protocol.EVAL_PART, seq, protocol.pack_part(p, last, b, r, w)).hex() for p, last, b, r in parts]
        products = [{"i": i, "j": j, "theta": t + 1, "ct": hexct(plain[(i, j)][t]),
                     "dec": None if plain[(i, j)][t] is BOTTOM else format(textbook.dec(pk, skd, plain[(i, j)][t]), "x")}
                    for i in range(m) for j in cols for t in range(2) if (i, j) in plain]
        if tamper is None:
            for pr in products:
                psi_products.setdefault((pr["i"], pr["j"]), {})[pr["theta"]] = int(pr["dec"], 16)
        exchanges.append({"seq": seq, "cycle": protocol.cycle_of_seq(seq, first_cycle), "rows": rows, "cols": cols,
                          "order": "by column" if by_column else "by row", "xi": [xi_values[j] for j in cols],
                          "tampered": None if tamper is None else {"position": tamper[0], "theta": tamper[1] + 1},
                          "eval": eval_frame.hex(), "parts": frames, "eval_bottoms": [list(b) for b in bottoms], "products": products})
    gpsi = gphi * gxi
    psi = []
    for i in range(m):
        acc = sum(encoder.signed_magnitude(psi_products[(i, j)][1], psi_products[(i, j)][2], pk.p) for j in range(n))
        psi.append({"row": i, "acc": acc, "value": acc * gpsi.denominator / gpsi.numerator})

    def hdr(ftype, seq, length, magic=b"KS", version=protocol.VERSION):
        return struct.pack(">2sBBII", magic, version, ftype, seq, length)

    good_hello = plant_hello.pack()

    def hello_with(gamma_text=None, fingerprint=None):
        h = plant_hello if fingerprint is None else protocol.Hello(w, m, n, fingerprint, hello.phi_digest, hello.gamma_phi, first_cycle)
        p = h.pack()
        if gamma_text is not None:
            g = gamma_text.encode("ascii")
            p = p[:52] + struct.pack(">QH", first_cycle, len(g)) + g
        return p

    pre = exchanges[0]
    refused = [
        ("bad magic", False, b"GET / HTTP/1.0\r\n\r\n", protocol.E_MAGIC, 0, True, None),
        ("protocol version 2", False, hdr(protocol.HELLO, 0, len(good_hello), version=2) + good_hello, protocol.E_MAGIC, 0, True, None),
        ("frame over the cap (length 2^32 - 1)", False, hdr(protocol.EVAL, 8, 0xFFFFFFFF), protocol.E_TOO_LARGE, 8, True, None),
        ("truncated: payload stalls", True, hdr(protocol.EVAL, 8, 100) + b"x" * 10, protocol.E_TRUNCATED, 8, True, "stall"),
        ("truncated: peer half-closes inside the payload", True, hdr(protocol.EVAL, 8, 100) + b"x" * 10, protocol.E_TRUNCATED, 8, True, "shut_wr"),
        ("truncated: header stalls", False, hdr(protocol.HELLO, 0, 0)[:7], protocol.E_TRUNCATED, 0, True, "stall"),
        ("EVAL before HELLO", False, bytes.fromhex(pre["eval"]), protocol.E_NO_HELLO, 8, True, None),
        ("unknown type before HELLO", False, protocol.frame(0x07, 3, b""), protocol.E_NO_HELLO, 3, True, None),
        ("HELLO with seq 1", False, protocol.frame(protocol.HELLO, 1, good_hello), protocol.E_SEQUENCE, 1, True, None),
        ("HELLO too short", False, protocol.frame(protocol.HELLO, 0, good_hello[:61]), protocol.E_MALFORMED, 0, True, None),
        ("HELLO with gamma '1e15'", False, protocol.frame(protocol.HELLO, 0, hello_with("1e15")), protocol.E_MALFORMED, 0, True, None),
        ("HELLO with gamma '2000000000000000/2'", False, protocol.frame(protocol.HELLO, 0, hello_with("2000000000000000/2")), protocol.E_MALFORMED, 0, True, None),
        ("HELLO with gamma '1000000000000000/1'", False, protocol.frame(protocol.HELLO, 0, hello_with("1000000000000000/1")), protocol.E_MALFORMED, 0, True, None),
        ("HELLO with gamma ' 1000000000000000'", False, protocol.frame(protocol.HELLO, 0, hello_with(" 1000000000000000")), protocol.E_MALFORMED, 0, True, None),
        ("HELLO with gamma 10^14 (canonical, another value)", False, protocol.frame(protocol.HELLO, 0, hello_with("100000000000000")), protocol.E_KEYSET, 0, True, None),
        ("HELLO of another key set", False, protocol.frame(protocol.HELLO, 0, hello_with(fingerprint="0123456789abcdef")), protocol.E_KEYSET, 0, True, None),
        ("a second HELLO", True, protocol.frame(protocol.HELLO, 0, good_hello), protocol.E_SEQUENCE, 0, True, None),
        ("unknown type after HELLO", True, protocol.frame(0x07, 8, b""), protocol.E_TYPE, 8, False, None),
        ("EVAL with reply order 2", True, bytes.fromhex(pre["eval"])[:12 + 8] + b"\x02" + bytes.fromhex(pre["eval"])[12 + 9:], protocol.E_MALFORMED, 8, False, None),
        ("EVAL with a row outside Phi (rows 2, 0, 3)", True, protocol.frame(protocol.EVAL, 8, bytes([3, 2, 0, 3]) + bytes.fromhex(pre["eval"])[16:]),
         protocol.E_MALFORMED, 8, False, None),
        ("EVAL with a duplicate column", True, protocol.frame(protocol.EVAL, 8, bytes.fromhex(pre["eval"])[12:17] + bytes([0, 0, 2]) + bytes.fromhex(pre["eval"])[20:]),
         protocol.E_MALFORMED, 8, False, None),
        ("EVAL one byte short", True, protocol.frame(protocol.EVAL, 8, bytes.fromhex(pre["eval"])[12:-1]), protocol.E_MALFORMED, 8, False, None),
    ]
    doc = {
        "format": "khe-stage/protocol-vectors/v3",
        "note": "throwaway test key set; never used for anything else",
        "key_files": key_files,
        "controller": {"kind": "pid", "Phi": Phi, "gamma_phi": str(gphi), "gamma_xi": str(gxi), "u_row": m - 1, "y_column": n - 1},
        "enc_phi_file": enc_phi_file,
        "phi_digest": {"input": digest_input.hex(), "digest": hello.phi_digest.hex()},
        "hello": protocol.frame(protocol.HELLO, 0, good_hello).hex(),
        "hello_ok": protocol.frame(protocol.HELLO_OK, 0, good_hello).hex(),
        "first_cycle": first_cycle,
        "exchanges": exchanges,
        "psi": psi,
        "refused": [{"name": name, "after_hello": after, "frame": data.hex(), "code": code, "seq": seq, "closes": closes, "then": then}
                    for name, after, data, code, seq, closes, then in refused],
    }
    json.dump(doc, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
