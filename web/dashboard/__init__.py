"""The viser dashboard: 3D scene, therapist panels, the live sink stage and replay."""

from gazetable.web.dashboard.live import DashboardStage, LiveFrame, LiveState, live_frame
from gazetable.web.dashboard.server import Dashboard

__all__ = ["Dashboard", "DashboardStage", "LiveFrame", "LiveState", "live_frame"]
