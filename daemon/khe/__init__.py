"""The keyed-homomorphic encryption scheme: the textbook oracle, the optimised path, key files."""
