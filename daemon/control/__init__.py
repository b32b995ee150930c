"""Control design and analysis: Φ from parameters, closed-loop analysis, references, virtual time."""
