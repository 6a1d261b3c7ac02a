"""The one exception root of the codecs."""


class ProtocolError(ValueError):
    """Bytes or fields that do not form a valid message of the protocol."""
