"""The HTTP API: ``create_app(settings)`` builds it; nothing is built at import.

Endpoints (``POST`` ones need ``Authorization: Bearer <token>``; OpenAPI at ``/docs``):

- ``GET /api/health``, ``GET /api/status``, ``POST /api/estop``, ``POST /api/reset``;
- ``POST /api/trials`` (201 ``{id}``; 409 while another runs; 422 naming the field),
  ``GET /api/trials?limit=&offset=``, ``GET /api/trials/{id}``,
  ``POST /api/trials/{id}/abort``, ``POST /api/trials/{id}/continue``;
- ``GET /api/camera/depth.png`` (503 before the first frame), ``GET /api/camera/geometry``;
- ``GET /api/events``: Server-Sent Events ``status`` (first), ``state``, ``trial``,
  ``step``, ``fault``.
"""

from grainctl.api.app import create_app

__all__ = ["create_app"]
