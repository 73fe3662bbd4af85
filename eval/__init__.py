"""Evaluation: the EPDMS scorer (`eval.scoring`), the adapter from scenes to the scorer,
the runner that plans and scores splits under nominal, sensor and prior corruptions, the
paper's tables and plots, the `eval/epdms.py` command line and the end-to-end demo
(`python -m eval.demo`)."""
