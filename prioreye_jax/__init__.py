"""PriorEye memory augmentation module in JAX: `Config`, `init`, `apply`.

    import prioreye_jax as pe
    params, state = pe.init(jax.random.key(0), pe.Config())
    S_out, state, aux = pe.apply(params, state, S, V, X, mask)

The Flax Linen wrapper is `prioreye_jax.flax.MemoryAugmentation`; the PyTorch checkpoint
converter is `prioreye_jax.convert`.
"""

from prioreye_jax.config import Config
from prioreye_jax.module import AUX_KEYS, Params, apply, init, param_count

__all__ = ["AUX_KEYS", "Config", "Params", "apply", "init", "param_count"]
