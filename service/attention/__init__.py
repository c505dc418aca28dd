"""Attention (issue 5): table objects, the 3D map with visibility and occlusion, the Bayesian
target posterior with learned per-child priors, episodes and captions."""

from gazetable.service.attention.events import EventInbox
from gazetable.service.attention.stages import AttentionStage, EpisodeStage, MapStage, ObjectsStage

__all__ = ["AttentionStage", "EpisodeStage", "EventInbox", "MapStage", "ObjectsStage"]
