"""Drivers for the lab's hardware: Pololu Maestro (serial) and OptiTrack NatNet (UDP)."""
