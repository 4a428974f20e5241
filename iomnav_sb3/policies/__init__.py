"""SB3 policies for IOM navigation: the IOM + NTMA features extractor, its ablations, and the policies."""

from iomnav_sb3.policies.buffer import FastSequenceBuffer, PaddedDictRolloutBuffer
from iomnav_sb3.policies.extractor import OBSTACLE_MEMORIES, TARGET_AGGREGATIONS, TURN_MEMORIES, IOMNavExtractor
from iomnav_sb3.policies.feedforward import IOMMultiInputPolicy
from iomnav_sb3.policies.parts import ExtractorPart
from iomnav_sb3.policies.recurrent import IOMLstmPolicy
from iomnav_sb3.policies.sequences import SequenceBatch
from iomnav_sb3.policies.tpn import TPNLstmPolicy

__all__ = [
    "ExtractorPart",
    "OBSTACLE_MEMORIES",
    "TARGET_AGGREGATIONS",
    "TURN_MEMORIES",
    "FastSequenceBuffer",
    "IOMLstmPolicy",
    "IOMMultiInputPolicy",
    "IOMNavExtractor",
    "PaddedDictRolloutBuffer",
    "SequenceBatch",
    "TPNLstmPolicy",
]
