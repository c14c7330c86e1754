"""``probeflow-eval recommend``: from a policy to one recommended solver spec, with its evidence.

>>> from probeflow_eval.recommend import RecommendConfig, Recommendation
>>> config = RecommendConfig.resolve(policy="metaworld_wall_multimodal", quick=True)   # doctest: +SKIP
>>> Recommendation(config, "runs/recommend").run().spec                                  # doctest: +SKIP
'euler:n=2'

Stages (``pipeline``): record chunks under the reference on calibration seeds, screen every family offline on
them (``screen``), find the cheapest fixed Euler that reaches the reference closed loop on fresh seeds, confirm
the shortlisted settings on the same episodes, and decide by the rule in ``decide`` (README "Which solver for
my policy"); ``report`` renders the output directory.
"""

from probeflow_eval.recommend.config import RecommendConfig
from probeflow_eval.recommend.decide import DECIDERS, Decision, Objective, decide, ladder_search
from probeflow_eval.recommend.pipeline import Recommendation, StageInterrupted

__all__ = [
    "DECIDERS",
    "Decision",
    "Objective",
    "RecommendConfig",
    "Recommendation",
    "StageInterrupted",
    "decide",
    "ladder_search",
]
