"""The stages a run and a download go through, named once: their wire spelling in the worker's
messages and the label the panel and the batch show. Standard library only."""

from __future__ import annotations

from enum import StrEnum


class Stage(StrEnum):
    """What a ``progress`` event counts; the value is its wire spelling."""

    STAGE1 = "stage1"
    STAGE2 = "stage2"
    DOWNLOAD = "download"

    @property
    def label(self) -> str:
        """The stage as the panel and the batch's bars name it: "Stage I", "Stage II", "Downloading"."""
        return _LABELS[self]

    @classmethod
    def numbered(cls, number: int) -> Stage:
        """Stage I or II by its number in the paper (1, 2)."""
        return cls(f"stage{number}")


_LABELS = {Stage.STAGE1: "Stage I", Stage.STAGE2: "Stage II", Stage.DOWNLOAD: "Downloading"}


def stage_label(stage: str) -> str:
    """The label of a stage's wire spelling, or the spelling itself for a stage this side does
    not know (a newer worker's)."""
    return Stage(stage).label if stage in Stage._value2member_map_ else stage
