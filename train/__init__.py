"""Planners with and without PriorEye, and their training (optax, orbax, jax.sharding).

- `train.planners.LatentTransFuser`: the LTF-like planner (`use_priors` toggles the module).
- `train.pipeline.build_batch`: fixed-shape batches from a split + retriever.
- `train.trainer.train_and_evaluate`: the resumable training loop (`train/main.py`).
- `train.predict.load_planner`: a trained planner for evaluation.
"""
