"""The paper's evaluation protocol: fixed episode lists, agents, metrics tables."""

from iomnav_sb3.evaluation.agents import REFERENCE_AGENTS, ModelAgent, OracleAgent, RandomAgent, reference_agent
from iomnav_sb3.evaluation.episodes import EpisodeSpec, evaluation_episodes
from iomnav_sb3.evaluation.evaluator import evaluate, run_episodes
from iomnav_sb3.evaluation.report import markdown_table, report_markdown, write_report

__all__ = [
    "REFERENCE_AGENTS",
    "EpisodeSpec",
    "ModelAgent",
    "OracleAgent",
    "RandomAgent",
    "evaluate",
    "evaluation_episodes",
    "markdown_table",
    "reference_agent",
    "report_markdown",
    "run_episodes",
    "write_report",
]
