"""Convert the authors' PyTorch state dict (MODULE.md key layout) to `Params` + state, and back.

Plain arrays in and out (anything `np.asarray` accepts, torch CPU tensors included); torch
itself is not needed. Only the official variant has a PyTorch layout.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from prioreye_jax.config import Config
from prioreye_jax.module import NORMS, Params, initial_state

ANCHOR_KEY = "memory_attention.in_proj_weight"  # present in every official configuration
PHI = "memory_projection.projection."
_BATCH_NORM_STATS = ("running_mean", "running_var", "num_batches_tracked")


def find_prefix(state_dict: Mapping[str, Any]) -> str:
    """The key prefix under which the module's weights sit (e.g. `_memory_module.`).

    Raises a ValueError when no key or more than one prefix ends in
    `memory_attention.in_proj_weight`.
    """
    prefixes = sorted(k[: -len(ANCHOR_KEY)] for k in state_dict if k.endswith(ANCHOR_KEY))
    if not prefixes:
        raise ValueError(
            f"no key ends in {ANCHOR_KEY!r}: this state dict holds no memory augmentation "
            f"module ({len(state_dict)} keys, e.g. {sorted(state_dict)[:3]})"
        )
    if len(prefixes) > 1:
        raise ValueError(
            f"several memory modules in this state dict: prefixes {prefixes}; pass one"
        )
    return prefixes[0]


def _torch_keys(config: Config) -> set[str]:
    """Every key (without prefix) the release's module has for this config."""
    keys = {"memory_attention.in_proj_weight", "memory_attention.in_proj_bias"}
    keys |= {"memory_attention.out_proj.weight", "memory_attention.out_proj.bias"}
    keys |= {f"memory_gate.{i}.{p}" for i in (0, 2) for p in ("weight", "bias")}
    keys |= {f"{norm}.{p}" for norm in NORMS for p in ("weight", "bias")}
    if config.use_persistent:
        keys.add("persistent_memory")
    if config.has_phi:
        for i in (0, 1, 3, 4):
            keys |= {f"{PHI}{i}.weight", f"{PHI}{i}.bias"}
        for i in (1, 4):
            keys |= {f"{PHI}{i}.{s}" for s in _BATCH_NORM_STATS}
    return keys


def _infer_config(arrays: Mapping[str, np.ndarray]) -> Config:
    """Sizes and components from shapes; heads, dropout and distance stay at defaults."""
    dim = arrays["memory_attention.in_proj_weight"].shape[1]
    gate_inputs = arrays["memory_gate.0.weight"].shape[1]
    cues = gate_inputs - 2 * dim
    if cues not in (0, 2):
        raise ValueError(
            f"gate input width {gate_inputs} = 2D + {cues}: cannot tell whether the gate sees "
            "d or c; pass config= with gate_distance / gate_cosine set"
        )
    fields: dict[str, Any] = {"dim": dim, "gate_distance": cues == 2, "gate_cosine": cues == 2}
    if "persistent_memory" in arrays:
        fields["num_persistent"] = arrays["persistent_memory"].shape[-2]
    else:
        fields["use_persistent"] = False
    if f"{PHI}0.weight" in arrays:
        fields["prior_dim"] = arrays[f"{PHI}0.weight"].shape[1]
    else:
        fields["use_visual"] = False
    return Config(**fields)


def _expected_shapes(config: Config) -> dict[str, tuple[int, ...]]:
    d, dm, k = config.dim, config.prior_dim, config.num_persistent
    shapes = {
        "memory_attention.in_proj_weight": (3 * d, d),
        "memory_attention.in_proj_bias": (3 * d,),
        "memory_attention.out_proj.weight": (d, d),
        "memory_attention.out_proj.bias": (d,),
        "memory_gate.0.weight": (config.gate_hidden, config.gate_inputs),
        "memory_gate.0.bias": (config.gate_hidden,),
        "memory_gate.2.weight": (d, config.gate_hidden),
        "memory_gate.2.bias": (d,),
        "persistent_memory": (1, k, d),
        f"{PHI}0.weight": (d, dm, 1),
        f"{PHI}3.weight": (d, d, 3),
    }
    for norm in NORMS:
        shapes[f"{norm}.weight"] = shapes[f"{norm}.bias"] = (d,)
    for i in (0, 1, 3, 4):
        shapes[f"{PHI}{i}.bias"] = (d,)
    for i in (1, 4):
        shapes[f"{PHI}{i}.weight"] = (d,)
        shapes[f"{PHI}{i}.running_mean"] = shapes[f"{PHI}{i}.running_var"] = (d,)
        shapes[f"{PHI}{i}.num_batches_tracked"] = ()
    return shapes


def from_torch_state_dict(
    state_dict: Mapping[str, Any], prefix: str | None = None, *, config: Config | None = None
) -> tuple[Params, dict[str, Any]]:
    """Load the release's `MemoryAugmentationModule` weights.

    Args:
        state_dict: key -> array (numpy or torch CPU tensors). Keys of other modules (a
            whole planner checkpoint) are ignored.
        prefix: e.g. `"_memory_module."`; None finds it (the unique prefix of
            `memory_attention.in_proj_weight`).
        config: the configuration to load into (official variant). None infers sizes and
            components from the shapes, with num_heads, dropout and distance at their
            defaults; pass a config for other head counts or a single gate cue.
    Returns:
        (params, state) for `prioreye_jax.apply`.
    """
    if prefix is None:
        prefix = find_prefix(state_dict)
    arrays = {
        key[len(prefix) :]: np.asarray(value)
        for key, value in state_dict.items()
        if key.startswith(prefix)
    }
    if ANCHOR_KEY not in arrays:
        raise ValueError(f"no key {prefix + ANCHOR_KEY!r} in the state dict; check prefix")
    if config is None:
        config = _infer_config(arrays)
    if config.variant != "official":
        raise ValueError("only variant='official' has a PyTorch state-dict layout")
    expected = _torch_keys(config)
    missing, unexpected = sorted(expected - set(arrays)), sorted(set(arrays) - expected)
    if missing or unexpected:
        raise ValueError(
            f"state dict under prefix {prefix!r} does not fit {config}: missing {missing}, "
            f"unexpected {unexpected}"
        )
    shapes = _expected_shapes(config)
    for key in sorted(expected):
        if arrays[key].shape != shapes[key]:
            raise ValueError(
                f"{prefix}{key} has shape {arrays[key].shape}, expected {shapes[key]} for {config}"
            )

    dim = config.dim

    def f32(key: str, transform: Any = None) -> jax.Array:
        value = np.asarray(arrays[key], np.float32)
        return jnp.asarray(value if transform is None else transform(value))

    def linear(name: str) -> dict[str, jax.Array]:
        return {"kernel": f32(f"{name}.weight", np.transpose), "bias": f32(f"{name}.bias")}

    def affine(name: str) -> dict[str, jax.Array]:
        return {"scale": f32(f"{name}.weight"), "bias": f32(f"{name}.bias")}

    weights: dict[str, Any] = {}
    if config.use_persistent:
        weights["persistent"] = f32("persistent_memory", lambda w: w[0])
    if config.has_phi:
        weights["phi"] = {
            "conv1": {
                "kernel": f32(f"{PHI}0.weight", lambda w: w[:, :, 0].T),
                "bias": f32(f"{PHI}0.bias"),
            },
            "bn1": affine(f"{PHI}1"),
            # torch [out, in, tap] -> [in, tap, out]
            "conv3": {
                "kernel": f32(f"{PHI}3.weight", lambda w: w.transpose(1, 2, 0)),
                "bias": f32(f"{PHI}3.bias"),
            },
            "bn3": affine(f"{PHI}4"),
        }
    weights["attention"] = {
        # torch packs [q; k; v] rows in one [3D, D] in-projection
        "query": {
            "kernel": f32("memory_attention.in_proj_weight", lambda w: w[:dim].T),
            "bias": f32("memory_attention.in_proj_bias", lambda b: b[:dim]),
        },
        "key_value": {
            "kernel": f32("memory_attention.in_proj_weight", lambda w: w[dim:].T),
            "bias": f32("memory_attention.in_proj_bias", lambda b: b[dim:]),
        },
        "out": linear("memory_attention.out_proj"),
    }
    weights["gate"] = {"hidden": linear("memory_gate.0"), "out": linear("memory_gate.2")}
    for norm in NORMS:
        weights[norm] = affine(norm)

    state = initial_state(config)
    if config.has_phi:
        for name, index in (("bn1", 1), ("bn3", 4)):
            state["phi"][name] = {
                "mean": f32(f"{PHI}{index}.running_mean"),
                "var": f32(f"{PHI}{index}.running_var"),
                "count": jnp.asarray(arrays[f"{PHI}{index}.num_batches_tracked"], jnp.int32),
            }
    return Params(config, weights), state


def to_torch_state_dict(
    params: Params, state: Mapping[str, Any], prefix: str = ""
) -> dict[str, np.ndarray]:
    """The inverse of `from_torch_state_dict`: torch key layout, numpy arrays.

    float32 weights, `num_batches_tracked` as int64 (torch's dtype); `prefix` is prepended
    to every key. Load into torch with
    `module.load_state_dict({k: torch.from_numpy(v) for k, v in d.items()})`.
    """
    config = params.config
    if config.variant != "official":
        raise ValueError("only variant='official' has a PyTorch state-dict layout")
    w = jax.tree_util.tree_map(np.asarray, params.weights)
    out: dict[str, np.ndarray] = {}

    def put(key: str, value: np.ndarray) -> None:
        out[prefix + key] = np.array(value, order="C")  # a copy; keeps 0-d arrays 0-d

    if config.use_persistent:
        put("persistent_memory", w["persistent"][None])
    if config.has_phi:
        phi = w["phi"]
        put(f"{PHI}0.weight", phi["conv1"]["kernel"].T[:, :, None])
        put(f"{PHI}0.bias", phi["conv1"]["bias"])
        put(f"{PHI}3.weight", phi["conv3"]["kernel"].transpose(2, 0, 1))
        put(f"{PHI}3.bias", phi["conv3"]["bias"])
        for name, index in (("bn1", 1), ("bn3", 4)):
            stats = state["phi"][name]
            put(f"{PHI}{index}.weight", phi[name]["scale"])
            put(f"{PHI}{index}.bias", phi[name]["bias"])
            put(f"{PHI}{index}.running_mean", np.asarray(stats["mean"]))
            put(f"{PHI}{index}.running_var", np.asarray(stats["var"]))
            put(f"{PHI}{index}.num_batches_tracked", np.asarray(stats["count"], np.int64))
    attention = w["attention"]
    in_kernel = np.concatenate([attention["query"]["kernel"], attention["key_value"]["kernel"]], 1)
    put("memory_attention.in_proj_weight", in_kernel.T)
    in_bias = np.concatenate([attention["query"]["bias"], attention["key_value"]["bias"]])
    put("memory_attention.in_proj_bias", in_bias)
    put("memory_attention.out_proj.weight", attention["out"]["kernel"].T)
    put("memory_attention.out_proj.bias", attention["out"]["bias"])
    for index, name in ((0, "hidden"), (2, "out")):
        put(f"memory_gate.{index}.weight", w["gate"][name]["kernel"].T)
        put(f"memory_gate.{index}.bias", w["gate"][name]["bias"])
    for norm in NORMS:
        put(f"{norm}.weight", w[norm]["scale"])
        put(f"{norm}.bias", w[norm]["bias"])
    return out
