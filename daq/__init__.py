"""Acquisition and I/O: the ENC3 codec and driver, storage, daemon and CLI."""
