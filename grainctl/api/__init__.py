"""The HTTP API: ``create_app(settings)`` builds it; nothing is built at import."""

from grainctl.api.app import create_app

__all__ = ["create_app"]
