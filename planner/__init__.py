"""planner: minimum-snap trajectories and their time allocation. Pure numerics, no I/O."""
from .trajectory import Samples, Trajectory, cost_and_gradient, min_snap, rescaled
from .validation import merge_repeated

__all__ = ["Samples", "Trajectory", "cost_and_gradient", "min_snap", "rescaled", "merge_repeated"]
