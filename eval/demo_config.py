"""Sizes of the end-to-end experiment (`python -m eval.demo --size ...`):

- `demo` (the default): the four models Tables 1, 3 and 4 need, P only and the blind
  baseline, one seed; <= 20 minutes on 2 CPU cores, on evaluation splits too small to
  resolve a few EPDMS points (its tables print their power). Its step count is the `demo`
  size's `optim.total_steps` in `train/configs/common.py`; `full` trains `FULL_STEPS`.
- `full`: every configuration of paper Table 5, the blind baseline, the route oracle and
  the GTRS-Dense-like scoring planner without and with PriorEye (Table 1), seeds 0, 1 and
  2, on powered evaluation splits (after the scene filter about 2000 test tokens, 300
  navhard entries and 1000 val tokens), at the demo's planner size trained `FULL_STEPS`
  = 3000 steps; about 5 minutes per LTF-family run on 2 CPU cores (36 runs: about 3 h)
  plus the scoring planners (not yet run): their targets (256 entries x the train
  split's tokens, scored once) and six much slower runs, data under `data/full/`.
  `--models blind,oracle` keeps Table 1's LTF family (12 runs, about 1.5 h in all).
- `paper`: the paper's LTF scale (D=256, 20k steps of batch 64) on 20k training tokens,
  every configuration with 3 seeds; meant for a GPU or a multi-day CPU run.

Every split but train goes through the NAVSIM-style `navsim` scene filter
(`eval.filters`); train drops only stationary egos.
All run on the OSM Berlin network shipped with SUMO. Splits are different simulation
seeds and time windows of the same city, as NAVSIM splits logs of the same cities:
train / val (ablations, paper Table 5) / test (one-stage, navtest-like) / navhard
(two-stage, navhard-like).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from scenes.observation import ObservationConfig
from train import configs


@dataclasses.dataclass(frozen=True)
class SplitPlan:
    """One split to generate (`scenes.generate.SplitConfig` fields of the same names)."""

    name: str
    seed: int
    tokens: int
    window_s: tuple[float, float]
    two_stage: bool = False
    stage2_per_group: int = 4
    insert_rate_per_s: float = 1.5
    # NAVSIM-style scene filter (`eval.filters.FILTERS`) applied to the generated tokens;
    # None keeps them all. `tokens` counts the tokens generated, before the filter.
    filter: str | None = "navsim"


@dataclasses.dataclass(frozen=True)
class ModelPlan:
    """One planner configuration to train: its table label and `train/configs/<config>.py`."""

    label: str
    config: str

    @classmethod
    def of(cls, config: str) -> ModelPlan:
        """The plan of `train/configs/<config>.py`, labelled by its `LABEL`."""
        return cls(configs.label(config), config)


# The roles the tables need (paper: LTF baseline, LTF + PriorEye), labelled by their configs.
BASELINE = ModelPlan.of("baseline")
PRIOREYE = ModelPlan.of("prioreye")
C_ONLY = ModelPlan.of("c_only")
P_ONLY = ModelPlan.of("p_only")
PSI_ONLY = ModelPlan.of("psi_only")
PHI_ONLY = ModelPlan.of("phi_only")
GATE_PLAIN = ModelPlan.of("gate_plain")
GATE_DISTANCE = ModelPlan.of("gate_distance")
GATE_COSINE = ModelPlan.of("gate_cosine")
PROXIMITY = ModelPlan.of("proximity")
# The second planner family of paper Table 1: the GTRS-Dense-like scoring planner
# (`train.planners.gtrs`) without and with the module at Q = 1025.
GTRS = ModelPlan.of("gtrs_baseline")
GTRS_PRIOREYE = ModelPlan.of("gtrs_prioreye")
# Headroom references (not in the paper): no observation at all, and privileged route input.
BLIND = ModelPlan.of("blind")
ORACLE = ModelPlan.of("oracle")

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

    data: the name of its bank and splits (default folder `data/<data>`); sizes that share
      the splits share the data.
    train_size: the size of `train/configs/*.py` (`tiny`, `demo`, `paper`).
    train_steps: override of `optim.total_steps` (None: the config's own).
    models: configurations to train, each with every seed in `seeds`.
    eval_batch_size: fixed planner batch in evaluation (one compile per split).
    observation: the onboard raster of every split (`scenes.observation`).
    """

    size: str
    data: str
    network: str
    splits: tuple[SplitPlan, ...]
    train_size: str
    models: tuple[ModelPlan, ...]
    seeds: tuple[int, ...]
    train_steps: int | None = None
    eval_batch_size: int = 32
    observation: ObservationConfig = dataclasses.field(default_factory=ObservationConfig)

    def select(
        self,
        *,
        models: Sequence[str] | None = None,
        seeds: Sequence[int] | None = None,
        steps: int | None = None,
        observation: ObservationConfig | None = None,
    ) -> DemoConfig:
        """This size with fewer models (config names, e.g. `("blind", "oracle")`; the
        tables' references `baseline` and `prioreye` are always kept), other seeds,
        another step count or another onboard raster. Raises ValueError naming what is not
        allowed."""
        out = self
        if models is not None:
            known = {m.config: m for m in self.models}
            unknown = [name for name in models if name not in known]
            if unknown:
                raise ValueError(
                    f"size {self.size!r} has no model {', '.join(map(repr, unknown))}; "
                    f"choose from {', '.join(known)}"
                )
            wanted = {BASELINE.config, PRIOREYE.config, *models}
            out = dataclasses.replace(
                out, models=tuple(m for m in self.models if m.config in wanted)
            )
        if seeds is not None:
            if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
                raise ValueError(f"seeds must be distinct non-negative integers, got {seeds}")
            out = dataclasses.replace(out, seeds=tuple(seeds))
        if steps is not None:
            if steps < 1:
                raise ValueError(f"steps must be a positive integer, got {steps}")
            out = dataclasses.replace(out, train_steps=steps)
        if observation is not None:
            out = dataclasses.replace(out, observation=observation)
        return out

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
    # Generated counts; the filter keeps ~20-35% of a Berlin split under `navsim`
    # (scenes generator 4), so the demo's eval splits stay small: it is underpowered and
    # its tables say so. Training keeps every moving token (`stationary`): a token that
    # a constant-velocity plan already drives is still a lesson, and a CPU demo cannot
    # afford to generate three times the tokens to throw them away.
    SplitPlan("train", seed=0, tokens=3000, window_s=(20.0, 600.0), filter="stationary"),
    SplitPlan("val", seed=3, tokens=800, window_s=(20.0, 200.0)),
    SplitPlan("test", seed=1, tokens=1200, window_s=(150.0, 390.0)),
    SplitPlan(
        "navhard", seed=2, tokens=120, window_s=(40.0, 400.0), two_stage=True, stage2_per_group=3
    ),
)
# Powered sizes (issue: resolve a 2-point EPDMS difference): after the `navsim` filter
# about 2000 test tokens, 300 navhard entries and 1000 val tokens (generated: ~4x).
_FULL_SPLITS = (
    SplitPlan("train", seed=0, tokens=6000, window_s=(20.0, 1200.0), filter="stationary"),
    SplitPlan("val", seed=3, tokens=4000, window_s=(20.0, 800.0)),
    SplitPlan("test", seed=1, tokens=8000, window_s=(150.0, 1950.0)),
    SplitPlan(
        "navhard", seed=2, tokens=1000, window_s=(40.0, 1800.0), two_stage=True, stage2_per_group=3
    ),
)
_PAPER_SPLITS = (
    SplitPlan("train", seed=0, tokens=20_000, window_s=(20.0, 1800.0)),
    SplitPlan("val", seed=3, tokens=4_000, window_s=(20.0, 800.0)),
    SplitPlan("test", seed=1, tokens=8_000, window_s=(20.0, 1800.0)),
    # navhard-two-stage: 450 stage-1 entries after filtering, ~12 stage-2 starts each
    # (paper: 5462).
    SplitPlan(
        "navhard",
        seed=2,
        tokens=1_500,
        window_s=(40.0, 1800.0),
        two_stage=True,
        stage2_per_group=12,
    ),
)

SIZES = ("demo", "full", "paper")
# The full size trains 3x the demo's steps. Measured on its generator-5 splits (README,
# Results): at 1000 steps LTF lost to the blind planner by 8.7 points and the route
# oracle was level with LTF; at 3000, LTF is level with the blind planner, the oracle
# beats LTF by 11.3 and PriorEye by 7.7 (all on test, 3 seeds, paired 95% intervals). The
# planners that use their inputs were still learning at 1000; the blind one was not.
FULL_STEPS = 3000


_ALL_MODELS = (
    BASELINE,
    PRIOREYE,
    C_ONLY,
    P_ONLY,
    PSI_ONLY,
    PHI_ONLY,
    GATE_PLAIN,
    GATE_DISTANCE,
    GATE_COSINE,
    PROXIMITY,
    BLIND,
    ORACLE,
    GTRS,
    GTRS_PRIOREYE,
)


def get_config(size: str = "demo") -> DemoConfig:
    """The experiment's sizes (see the module docstring)."""
    demo = DemoConfig(
        size="demo",
        data="demo",
        network="berlin",
        splits=_DEMO_SPLITS,
        train_size="demo",
        models=(BASELINE, PRIOREYE, C_ONLY, P_ONLY, BLIND),
        seeds=(0,),
    )
    if size == "demo":
        return demo
    if size == "full":  # every configuration, three seeds, powered evaluation splits
        return dataclasses.replace(
            demo,
            size="full",
            data="full",
            splits=_FULL_SPLITS,
            models=_ALL_MODELS,
            seeds=(0, 1, 2),
            train_steps=FULL_STEPS,
        )
    if size == "paper":
        return DemoConfig(
            size="paper",
            data="paper",
            network="berlin",
            splits=_PAPER_SPLITS,
            train_size="paper",
            models=_ALL_MODELS,
            seeds=(0, 1, 2),
        )
    raise ValueError(f"unknown demo size {size!r}; use one of {SIZES}")
