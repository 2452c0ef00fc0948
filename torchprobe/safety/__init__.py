"""The safety layer under every planner: oriented-box geometry, the footprint and
terminal margins kept in the solve, and the final check with its braking fallback
(DESIGN.md, Safety layer)."""
from .geometry import box_corners, box_disc_distance, box_distance, boxes_overlap
from .layer import (RSS_STEPS, AgentBodies, SafetyCheck, agent_bodies, barrier, body_radius, check_bodies,
                    check_plans, cover_radius, footprint_margins, guarded_modes, rss_margins)

__all__ = ["RSS_STEPS", "AgentBodies", "SafetyCheck", "agent_bodies", "barrier", "body_radius", "box_corners",
           "box_disc_distance", "box_distance", "boxes_overlap", "check_bodies", "check_plans", "cover_radius",
           "footprint_margins", "guarded_modes", "rss_margins"]
