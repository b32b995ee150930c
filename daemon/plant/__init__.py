"""The plant side: typed fault and cycle records, the 10 ms loop, its statistics, assembly from a config."""
