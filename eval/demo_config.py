"""Sizes of the end-to-end demo (`python -m eval.demo`): `demo` (the default, <= 20 minutes
on 2 CPU cores) and `full` (the documented larger setting: every configuration of the
paper's tables with 3 seeds, hours on a CPU).

Both run on the OSM Berlin network shipped with SUMO. Splits are different simulation
seeds and time windows of the same city, as NAVSIM splits logs of the same cities:
train / val (ablations, paper Table 5) / test (one-stage, navtest-like) / navhard
(two-stage, navhard-like).
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class SplitPlan:
    """One split to generate (`scenes.dataset.SplitConfig` fields of the same names)."""

    name: str
    seed: int
    tokens: int
    window_s: tuple[float, float]
    two_stage: bool = False
    stage2_per_group: int = 4
    insert_rate_per_s: float = 1.5


@dataclasses.dataclass(frozen=True)
class ModelPlan:
    """One planner configuration to train: its table label and `train/configs/<config>.py`."""

    label: str
    config: str


# Table labels of the roles the tables need (paper: LTF baseline, LTF + PriorEye).
BASELINE = ModelPlan("LTF", "baseline")
PRIOREYE = ModelPlan("LTF + PriorEye", "prioreye")
C_ONLY = ModelPlan("C only", "c_only")
P_ONLY = ModelPlan("P only", "p_only")
PSI_ONLY = ModelPlan("C = psi(X)", "psi_only")
PHI_ONLY = ModelPlan("C = phi(V)", "phi_only")
GATE_PLAIN = ModelPlan("G([S; S~])", "gate_plain")
GATE_DISTANCE = ModelPlan("G([S; S~; d])", "gate_distance")
GATE_COSINE = ModelPlan("G([S; S~; c])", "gate_cosine")
PROXIMITY = ModelPlan("Proximity-based", "proximity")

# Paper Table 5 rows: (description, configuration label, model); P + C is PRIOREYE.
ABLATION_ROWS: tuple[tuple[str, str, ModelPlan], ...] = (
    ("Retrieval strategy", "Proximity-based", PROXIMITY),
    ("Retrieval strategy", "Intention-guided", PRIOREYE),
    ("Memory components", "P only", P_ONLY),
    ("Memory components", "C only", C_ONLY),
    ("Memory components", "P + C", PRIOREYE),
    ("Contextual memory", "C = psi(X)", PSI_ONLY),
    ("Contextual memory", "C = phi(V)", PHI_ONLY),
    ("Contextual memory", "C = phi(V) + psi(X)", PRIOREYE),
    ("Memory gate", "G([S; S~])", GATE_PLAIN),
    ("Memory gate", "G([S; S~; d])", GATE_DISTANCE),
    ("Memory gate", "G([S; S~; c])", GATE_COSINE),
    ("Memory gate", "G([S; S~; d; c])", PRIOREYE),
)


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Everything the demo builds.

    train_size: the size of `train/configs/*.py` (`tiny`, `demo`, `full`).
    train_steps: override of `optim.total_steps` (None: the config's own).
    models: configurations to train, each with every seed in `seeds`.
    eval_batch_size: fixed planner batch in evaluation (one compile per split).
    """

    size: str
    network: str
    splits: tuple[SplitPlan, ...]
    train_size: str
    models: tuple[ModelPlan, ...]
    seeds: tuple[int, ...]
    train_steps: int | None = None
    eval_batch_size: int = 32

    def split(self, name: str) -> SplitPlan:
        """The split called `name`."""
        for plan in self.splits:
            if plan.name == name:
                return plan
        raise ValueError(f"demo size {self.size!r} has no split {name!r}")

    @property
    def ablation_rows(self) -> tuple[tuple[str, str, ModelPlan], ...]:
        """The Table 5 rows whose models this size trains, for the groups where at least
        one ablation (a model other than the full PriorEye) is trained."""
        groups = {d for d, _, m in ABLATION_ROWS if m in self.models and m != PRIOREYE}
        return tuple(row for row in ABLATION_ROWS if row[0] in groups and row[2] in self.models)


_DEMO_SPLITS = (
    SplitPlan("train", seed=0, tokens=1200, window_s=(20.0, 200.0)),
    SplitPlan("val", seed=3, tokens=160, window_s=(20.0, 80.0)),
    SplitPlan("test", seed=1, tokens=160, window_s=(150.0, 210.0)),
    SplitPlan("navhard", seed=2, tokens=24, window_s=(40.0, 120.0), two_stage=True,
              stage2_per_group=3),
)
_FULL_SPLITS = (
    SplitPlan("train", seed=0, tokens=20_000, window_s=(20.0, 1800.0)),
    SplitPlan("val", seed=3, tokens=1_000, window_s=(20.0, 400.0)),
    SplitPlan("test", seed=1, tokens=2_000, window_s=(20.0, 600.0)),
    # navhard-two-stage: 450 stage-1 entries, ~12 stage-2 starts each (paper: 5462).
    SplitPlan("navhard", seed=2, tokens=450, window_s=(40.0, 900.0), two_stage=True,
              stage2_per_group=12),
)

SIZES = ("demo", "full")


def get_config(size: str = "demo") -> DemoConfig:
    """The demo's sizes. `demo`: the three models Tables 1, 3 and 4 need plus P only (Table
    5's memory components), one seed, 500 steps at the planner's demo width. `full`: every
    Table 5 configuration, seeds 0, 1, 2 (mean and spread), the planner's full size."""
    if size == "demo":
        return DemoConfig(
            size="demo",
            network="berlin",
            splits=_DEMO_SPLITS,
            train_size="demo",
            models=(BASELINE, PRIOREYE, C_ONLY, P_ONLY),
            seeds=(0,),
            train_steps=500,
        )
    if size == "full":
        return DemoConfig(
            size="full",
            network="berlin",
            splits=_FULL_SPLITS,
            train_size="full",
            models=(BASELINE, PRIOREYE, C_ONLY, P_ONLY, PSI_ONLY, PHI_ONLY, GATE_PLAIN,
                    GATE_DISTANCE, GATE_COSINE, PROXIMITY),
            seeds=(0, 1, 2),
        )
    raise ValueError(f"unknown demo size {size!r}; use one of {SIZES}")
