from sb3_anq.anq.anq import ANQ
from sb3_anq.anq.policies import ANQPolicy, MlpPolicy, SimEncoder

__all__ = ["ANQ", "ANQPolicy", "MlpPolicy", "SimEncoder"]
