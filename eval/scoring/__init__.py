"""NAVSIM-v2 EPDMS scorer: numpy/scipy/shapely only (no SUMO, no JAX).

Inputs are the small frozen dataclasses of ``eval.scoring.inputs`` (``Scene`` and its
parts); outputs are ``eval.scoring.results.TokenScore`` rows.
"""

from eval.scoring.config import ScoringConfig, VehicleConfig
from eval.scoring.inputs import (
    AGENT_KINDS,
    EgoHistory,
    MapAreas,
    ObjectKind,
    Objects,
    RedLights,
    Route,
    Scene,
    validate_poses,
    validate_scene,
)
from eval.scoring.results import METRIC_NAMES, Metrics, TokenScore

__all__ = [
    "AGENT_KINDS",
    "METRIC_NAMES",
    "EgoHistory",
    "MapAreas",
    "Metrics",
    "ObjectKind",
    "Objects",
    "RedLights",
    "Route",
    "Scene",
    "ScoringConfig",
    "TokenScore",
    "VehicleConfig",
    "validate_poses",
    "validate_scene",
]
