"""Closed-loop driving: a trained model brakes the ego in the built-in simulator.

``frames`` turns observations into contract frames, ``driver`` drives trails in lockstep and
scores them, ``references`` caches the model-free reference drives, ``thresholds`` holds the
brake rules, ``dagger`` the data aggregation that trains on states the model visits.
"""
from .driver import POLICIES, REFERENCES, TracePoint, TrailLog, drive, summarize
from .thresholds import BrakeRule, brake_threshold

__all__ = ["POLICIES", "REFERENCES", "BrakeRule", "TracePoint", "TrailLog", "brake_threshold", "drive", "summarize"]
