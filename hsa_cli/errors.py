"""One exception family for the whole tool.

Domain code raises these; only the CLI layer turns them into a one-line message and an
exit code (``exit_code``): 2 for bad input the user can fix, 1 for failures of the rig or
the run, 3 for a feature that is not built yet.
"""

from __future__ import annotations


class HsaError(Exception):
    """Base of every error the tool reports to the user as one line."""

    exit_code = 1


class InputError(HsaError):
    """Bad input: a CLI argument, a file, a key or a value that is not what was expected."""

    exit_code = 2


class ConfigError(InputError):
    """A rig, model, sim or trajectory TOML file is missing, malformed or inconsistent."""


class SafetyError(InputError):
    """A motion request outside the calibrated range or pulse window; refused before any byte."""


class RecordingError(InputError):
    """A recording (MCAP or CSV) that is corrupt, foreign or lacks what the command needs."""


class FitError(InputError):
    """Data that cannot identify the requested model (too few states, rank deficient...)."""


class HardwareError(HsaError):
    """The rig misbehaved: a port vanished, a device reported an error, nothing answered."""


class SerialTimeoutError(HardwareError):
    """A serial read or write did not complete in time."""


class SerialLinkError(SerialTimeoutError):
    """The serial line answered, but with garbled replies only (retries did not help).

    A SerialTimeoutError subclass so that whatever retries a timed-out exchange (the sweep's
    state retry) retries this too; its own name so that it is not called a timeout."""


class MaestroError(HardwareError):
    """The Maestro's error register reported one or more error bits."""


class MocapError(HardwareError):
    """The motion-capture stream is unreachable, silent or lacks a required body."""


class NotBuiltError(HsaError):
    """A feature that is planned but not built in this version."""

    exit_code = 3
