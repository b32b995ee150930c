"""Operations: the config schema, realtime settings, systemd notify, Prometheus metrics, the cycle log."""
