"""Result rows of the EPDMS scorer: one per token, plain floats, JSON/CSV friendly."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

METRIC_NAMES = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec")
MULTIPLIER_NAMES = ("nc", "dac", "ddc", "tlc")
WEIGHTED_NAMES = ("ep", "ttc", "lk", "hc", "ec")


@dataclass(frozen=True)
class Metrics:
    """The nine EPDMS sub-metrics of one trajectory (NaN where not computed).

    nc: no at-fault collision {0, 0.5, 1}; dac: drivable area {0, 1}; ddc: driving
    direction {0, 0.5, 1}; tlc: traffic lights {0, 1}; ep: ego progress [0, 1];
    ttc: time to collision {0, 1}; lk: lane keeping {0, 1}; hc: history comfort {0, 1};
    ec: extended comfort {0, 1}, NaN without a plan 0.5 s earlier.
    """

    nc: float = math.nan
    dac: float = math.nan
    ddc: float = math.nan
    tlc: float = math.nan
    ep: float = math.nan
    ttc: float = math.nan
    lk: float = math.nan
    hc: float = math.nan
    ec: float = math.nan

    def as_dict(self) -> dict[str, float]:
        """Sub-metric name -> value."""
        return asdict(self)


NAN_METRICS = Metrics()


@dataclass(frozen=True)
class TokenScore:
    """The scorer's row for one token.

    Attributes:
        token: the token's identifier.
        valid: False when the token could not be scored (``error`` says why); then all
            metrics are NaN and the score is NaN (aggregation skips invalid rows).
        error: empty when valid, else the reason.
        agent: the planner's sub-metrics before the human filter.
        reference: PDM-Closed's sub-metrics (the EP normaliser's other proposal).
        human: the logged human trajectory's sub-metrics (scored alone).
        filtered: the agent's sub-metrics after the human filter (== agent when the
            filter is off or the human scores no 0).
        score: EPDMS of the token from ``filtered``.
        progress: the agent's raw progress along the route centerline [m].
        final_pose: (x, y, heading) of the agent's planned final pose, world frame (used
            by the two-stage weights).
    """

    token: str
    valid: bool
    error: str = ""
    agent: Metrics = NAN_METRICS
    reference: Metrics = NAN_METRICS
    human: Metrics = NAN_METRICS
    filtered: Metrics = NAN_METRICS
    score: float = math.nan
    progress: float = math.nan
    final_pose: tuple[float, float, float] = field(default=(math.nan, math.nan, math.nan))

    def flat(self) -> dict[str, object]:
        """One flat mapping for CSV/JSON: token, valid, error, score, and
        ``<group>_<metric>`` for the four metric groups."""
        row: dict[str, object] = {
            "token": self.token,
            "valid": self.valid,
            "error": self.error,
            "score": self.score,
            "progress": self.progress,
        }
        for group in ("agent", "reference", "human", "filtered"):
            for name, value in getattr(self, group).as_dict().items():
                row[f"{group}_{name}"] = value
        return row
