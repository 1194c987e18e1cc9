"""The simulated rig: physical twin, Maestro emulator, NatNet server emulator, clocks."""
