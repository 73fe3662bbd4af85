"""Driving scenes on real road networks: SUMO road maps, libsumo traffic, NAVSIM-shaped
tokens, onboard and street-level renderers, sensor corruptions and splits on disk."""

from scenes.dataset import Split, SplitConfig, TwoStageEntry, generate_split, open_split
from scenes.geometry import PACIFICA, VehicleParams
from scenes.observation import ObservationConfig
from scenes.roadmap import LightLink, RoadMap
from scenes.tokens import Token, TokenConfig
from scenes.traffic import TrafficConfig, TrafficLog, Trip, simulate

__all__ = [
    "PACIFICA",
    "LightLink",
    "ObservationConfig",
    "RoadMap",
    "Split",
    "SplitConfig",
    "Token",
    "TokenConfig",
    "TrafficConfig",
    "TrafficLog",
    "TwoStageEntry",
    "Trip",
    "VehicleParams",
    "generate_split",
    "open_split",
    "simulate",
]
