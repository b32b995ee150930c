"""The encrypted controller ψ = Φξ: the encoder, Enc(Φ̄), the two sides' engines, the consistency check."""
