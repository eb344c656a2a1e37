"""sb3-anq: ANQ (Approximate Nearest-Neighbor Q Learning) for Stable-Baselines3."""

from sb3_anq.anq import ANQ, ANQPolicy, MlpPolicy, SimEncoder
from sb3_anq.memory import ANQMemory

__version__ = "0.3.0a0"

__all__ = ["ANQ", "ANQMemory", "ANQPolicy", "MlpPolicy", "SimEncoder", "__version__"]
