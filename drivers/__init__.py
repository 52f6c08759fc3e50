"""Sensor I/O: bytes in, typed measurements (companion.types) out, nothing else."""
