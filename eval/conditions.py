"""Evaluation conditions: nominal, one sensor corruption, or one prior corruption.

A condition has a short stable name used in result files ("nominal", "sensor/frost",
"prior/visual") and a label for tables as the paper prints them.
"""

from __future__ import annotations

from dataclasses import dataclass

from memory_bank import CORRUPTIONS as PRIOR_CORRUPTIONS
from scenes.corruptions import KINDS as SENSOR_CORRUPTIONS

_LABELS = {
    "fingerprints": "Fingerprints",
    "handprints": "Handprints",
    "frost": "Frost",
    "mud_mild": "Mud (Mild)",
    "mud_heavy": "Mud (Heavy)",
    "visual": "Visual",
    "spatial": "Spatial",
    "both": "Both",
}


@dataclass(frozen=True)
class Condition:
    """At most one corruption: `sensor` (onboard raster) or `prior` (retrieved priors)."""

    sensor: str | None = None
    prior: str | None = None

    def __post_init__(self) -> None:
        if self.sensor is not None and self.prior is not None:
            raise ValueError(
                f"condition has both sensor={self.sensor!r} and prior={self.prior!r}; "
                "evaluate one corruption at a time"
            )
        if self.sensor is not None and self.sensor not in SENSOR_CORRUPTIONS:
            raise ValueError(
                f"unknown sensor corruption {self.sensor!r}; choose one of {SENSOR_CORRUPTIONS}"
            )
        if self.prior is not None and self.prior not in PRIOR_CORRUPTIONS:
            raise ValueError(
                f"unknown prior corruption {self.prior!r}; choose one of {PRIOR_CORRUPTIONS}"
            )

    @property
    def name(self) -> str:
        """Stable key in result files: nominal, sensor/<kind> or prior/<kind>."""
        if self.sensor is not None:
            return f"sensor/{self.sensor}"
        if self.prior is not None:
            return f"prior/{self.prior}"
        return "nominal"

    @property
    def label(self) -> str:
        """Column or row label as in the paper's tables."""
        if self.sensor is not None:
            return _LABELS[self.sensor]
        if self.prior is not None:
            return _LABELS[self.prior]
        return "Nominal"


NOMINAL = Condition()


def parse(name: str) -> Condition:
    """Inverse of `Condition.name`: "nominal", "sensor/<kind>" or "prior/<kind>"."""
    if name == "nominal":
        return NOMINAL
    kind, _, value = name.partition("/")
    if kind == "sensor" and value:
        return Condition(sensor=value)
    if kind == "prior" and value:
        return Condition(prior=value)
    raise ValueError(
        f"unknown condition {name!r}; use 'nominal', 'sensor/<kind>' with kind in "
        f"{SENSOR_CORRUPTIONS} or 'prior/<kind>' with kind in {PRIOR_CORRUPTIONS}"
    )


def all_conditions(*, sensor: bool = True, prior: bool = True) -> tuple[Condition, ...]:
    """Nominal first, then every sensor corruption, then every prior corruption."""
    out = [NOMINAL]
    if sensor:
        out += [Condition(sensor=k) for k in SENSOR_CORRUPTIONS]
    if prior:
        out += [Condition(prior=k) for k in PRIOR_CORRUPTIONS]
    return tuple(out)


def parse_list(text: str) -> tuple[Condition, ...]:
    """Conditions from a comma list: `nominal`, `sensor` (all five), `prior` (all three),
    `all`, or single names such as `sensor/frost`; nominal always comes first, no
    duplicates."""
    chosen: list[Condition] = [NOMINAL]
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        if part == "all":
            found = all_conditions()
        elif part == "sensor":
            found = tuple(Condition(sensor=k) for k in SENSOR_CORRUPTIONS)
        elif part == "prior":
            found = tuple(Condition(prior=k) for k in PRIOR_CORRUPTIONS)
        else:
            found = (parse(part),)
        chosen += [c for c in found if c not in chosen]
    return tuple(chosen)
