"""Exception hierarchy: one root so callers can catch every library error at once."""


class SlamHilbertError(Exception):
    """Root of every error raised deliberately by slam_hilbert."""


class InputError(SlamHilbertError, ValueError):
    """Array arguments of the wrong shape, dtype, or with non-finite values."""


class NotFittedError(SlamHilbertError, RuntimeError):
    """A model was queried before it was trained."""


class LogFormatError(SlamHilbertError):
    """A log file (MCAP, CARMEN, relations) is malformed; the message names file and place."""


class TopicError(SlamHilbertError):
    """A required topic is missing or ambiguous in an MCAP log."""


class ConfigError(SlamHilbertError):
    """A configuration file or field is invalid."""


class PlacementError(InputError):
    """A log found no place in the prior map it was to be localized in or continue."""
