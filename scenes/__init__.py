"""Driving scenes on real road networks: libsumo traffic, NAVSIM-shaped tokens, onboard and
street-level renderers, sensor corruptions and splits on disk (read: ``scenes.split``;
written: ``scenes.generate``). Road maps, geometry and the vehicle box live one floor down,
in ``roads``."""

from scenes.generate import SplitConfig, generate_split, generate_splits
from scenes.observation import ObservationConfig
from scenes.split import Split, TwoStageEntry, open_split, split_key
from scenes.tokens import Token, TokenConfig
from scenes.traffic import TrafficConfig, TrafficLog, Trip, simulate

__all__ = [
    "ObservationConfig",
    "Split",
    "SplitConfig",
    "Token",
    "TokenConfig",
    "TrafficConfig",
    "TrafficLog",
    "TwoStageEntry",
    "Trip",
    "generate_split",
    "generate_splits",
    "open_split",
    "simulate",
    "split_key",
]
