"""A simulated ENC3 encoder board serving the protocol on a real pseudo-terminal."""
