"""Memory bank of geo-anchored street-level embeddings and the intention-guided retriever.

numpy only at query time (JAX appears only inside image encoders).
"""

from memory_bank.bank import Imperfections, MemoryBank
from memory_bank.lane_graph import GridIndex, LaneGraph, grid_index, wrap_angle
from memory_bank.networks import berlin_network, netgenerate, sumo_home
from memory_bank.retrieval import COMMANDS, Priors, Retriever

__all__ = [
    "COMMANDS",
    "Imperfections",
    "MemoryBank",
    "Priors",
    "Retriever",
    "GridIndex",
    "LaneGraph",
    "berlin_network",
    "grid_index",
    "netgenerate",
    "sumo_home",
    "wrap_angle",
]
