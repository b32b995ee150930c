# The paper's attack case 1: Φ61 (θ = 2, the magnitude of C_11 = −K_d/T_s) multiplied by λ = 12
# during 5–10 s.  Degrades tracking; KHE detects it at Eval.
attack:
  component: [6, 1, 2]
  lam: 12
  t0_s: 5.0
  t1_s: 10.0
