"""Fly the plan: the plan's continuous-time profile, an MPC over the autopilot's velocity loop, the sans-I/O tracker."""
from companion.tracking.mpc import LoopModel, MpcWeights
from companion.tracking.reference import PlanProfile
from companion.tracking.tracker import PlanTracker, Setpoint, TrackerConfig, TrackerLimits

__all__ = ["LoopModel", "MpcWeights", "PlanProfile", "PlanTracker", "Setpoint", "TrackerConfig", "TrackerLimits"]
