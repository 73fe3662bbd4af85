"""Planners that the memory augmentation module plugs into."""

from train.planners.ltf import LatentTransFuser

__all__ = ["LatentTransFuser"]
