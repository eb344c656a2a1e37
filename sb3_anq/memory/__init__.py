"""ANQ's memory (paper section 3.2): the key-value storage, its episode chains, its search index, and SB3's adapter."""

from sb3_anq.memory.buffer import ANQMemory, step_transitions
from sb3_anq.memory.episodes import EpisodeChains, episode_returns, trajectory_terms
from sb3_anq.memory.index import HNSWIndex, RowIndex, sorted_positions
from sb3_anq.memory.persistence import MEMORY_FORMAT_VERSION, NonFiniteError
from sb3_anq.memory.storage import ROW_FIELDS, KeyValueMemory

__all__ = [
    "MEMORY_FORMAT_VERSION",
    "ROW_FIELDS",
    "ANQMemory",
    "EpisodeChains",
    "HNSWIndex",
    "KeyValueMemory",
    "NonFiniteError",
    "RowIndex",
    "episode_returns",
    "sorted_positions",
    "step_transitions",
    "trajectory_terms",
]
