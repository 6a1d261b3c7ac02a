"""The one exception root of the application."""


class GrainctlError(Exception):
    """An application-level error with a message meant for the operator."""


class ConfigError(GrainctlError):
    """The configuration file is missing, unparsable or invalid; names the key and the reason."""
