# The paper's attack case 2: Φ55 (θ = 2, the DOB's d̂ self-coupling) multiplied by λ = 2 during
# 5–10 s.  Destabilizes the loop (spectral radius 1.757); KHE detects it at Eval.
attack:
  component: [5, 5, 2]
  lam: 2
  t0_s: 5.0
  t1_s: 10.0
