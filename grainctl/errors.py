"""The one exception root of the application."""


class GrainctlError(Exception):
    """An application-level error with a message meant for the operator."""


class ConfigError(GrainctlError):
    """The configuration file is missing, unparsable or invalid; names the key and the reason."""


class TrialError(GrainctlError):
    """A trial cannot run as requested on this rig; the message says why and what next."""


class CollectError(GrainctlError):
    """The collection cannot start or had to stop; the message says why and what next."""


class EvaluateError(GrainctlError):
    """The evaluation cannot start or had to stop; the message says why and what next."""


class Conflict(GrainctlError):
    """A command that the current state does not allow (HTTP 409)."""


class NotFound(GrainctlError):
    """No such trial (HTTP 404)."""


class Unavailable(GrainctlError):
    """What was asked for does not exist yet, e.g. no camera frame (HTTP 503)."""
