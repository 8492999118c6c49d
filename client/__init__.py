"""Sample client of the facetrack service: ``TrackClient`` and the ``facetrack-client`` CLI."""

from .api import ClientStats, FrameEvent, RoomSummary, SessionClosed, TrackClient, watch_room

__all__ = ["TrackClient", "FrameEvent", "SessionClosed", "ClientStats", "RoomSummary", "watch_room"]
