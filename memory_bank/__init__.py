"""Memory bank of geo-anchored street-level embeddings and the intention-guided retriever.

numpy only at query time (JAX appears only inside image encoders).
"""

from memory_bank.bank import Imperfections, MemoryBank
from memory_bank.corruptions import CORRUPTIONS, corrupt_priors
from memory_bank.importers import import_pickle_bank
from memory_bank.lane_graph import GridIndex, LaneGraph, grid_index, wrap_angle
from memory_bank.networks import berlin_network, netgenerate, sumo_home
from memory_bank.retrieval import COMMANDS, Priors, Retriever

__all__ = [
    "COMMANDS",
    "CORRUPTIONS",
    "Imperfections",
    "MemoryBank",
    "Priors",
    "Retriever",
    "GridIndex",
    "LaneGraph",
    "berlin_network",
    "corrupt_priors",
    "grid_index",
    "import_pickle_bank",
    "netgenerate",
    "sumo_home",
    "wrap_angle",
]
