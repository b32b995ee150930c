"""The controller process: Enc(Φ̄), pk and sk_h only, never sk_d."""
