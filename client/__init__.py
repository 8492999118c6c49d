"""Sample client of the facetrack service: ``TrackClient`` and the ``facetrack-client`` CLI."""

from .api import ClientStats, FrameEvent, SessionClosed, TrackClient

__all__ = ["TrackClient", "FrameEvent", "SessionClosed", "ClientStats"]
