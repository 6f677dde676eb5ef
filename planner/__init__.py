"""planner: minimum-snap trajectories and their time allocation. Pure numerics, no I/O."""
from .solve import cost_and_gradient, cost_hessian, min_snap, rescaled
from .trajectory import Samples, Trajectory
from .validation import merge_repeated

__all__ = ["Samples", "Trajectory", "cost_and_gradient", "cost_hessian", "min_snap", "rescaled", "merge_repeated"]
from .allocation import allocate, available_allocators, register_allocator, tvp_durations

__all__ += ["allocate", "available_allocators", "register_allocator", "tvp_durations"]
from .feasibility import AxisLimit, limit_ratios, scale_to_limits

__all__ += ["AxisLimit", "limit_ratios", "scale_to_limits"]
from .corridor import InfeasibleProblem, corridor_distance, min_snap_constrained

__all__ += ["InfeasibleProblem", "corridor_distance", "min_snap_constrained"]
from .stopandgo import stop_and_go_time
from .brake import brake_to_rest
from .leginput import LegLimits
from .timeopt import PlannedTrajectory, PlanReport, plan_leg
from .warmstart import LegStart, corner_frames, register_start

__all__ += ["LegLimits", "LegStart", "brake_to_rest", "PlannedTrajectory", "PlanReport", "corner_frames", "plan_leg", "register_start",
            "stop_and_go_time"]
